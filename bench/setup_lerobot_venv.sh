#!/usr/bin/env bash
# A separate venv with LeRobot, only for bench/bench_low_latency.py's side-by-side ACT timing.
# Python 3.12 + lerobot==0.6.1 (pulls its own torch 2.11 from PyPI, ~5 GB). Not part of set-up or CI.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${HIROBOT_PY312:-$(command -v python3.12 || echo "$HOME/.pyenv/versions/3.12.1/bin/python3.12")}"
[ -x "$PY" ] || { echo "setup_lerobot_venv: Python 3.12 not found (set HIROBOT_PY312)" >&2; exit 1; }
"$PY" -m venv "$ROOT/.venv-lerobot"
"$ROOT/.venv-lerobot/bin/pip" install -q --upgrade pip
"$ROOT/.venv-lerobot/bin/pip" install -q lerobot==0.6.1
echo "ready: $ROOT/.venv-lerobot"
