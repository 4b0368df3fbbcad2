"""Low-level chunk latency on this CPU: p50/p95 with torch at 1 and 2 threads, per domain camera
count (and p50 of a guided chunk, which runs half the Euler steps: what the node makes under an
unchanged command), for the shipped architecture (random weights: latency does not depend on them),
parameters and peak memory (max RSS of this process); and, in the same run, LeRobot's ACT (default config, random
weights) on the same input shapes, in its own venv (bench/setup_lerobot_venv.sh), with the ratio.

  source scripts/env.bash && python bench/bench_low_latency.py
"""

from __future__ import annotations

import json
import os
import pathlib
import resource
import subprocess
import time

import numpy as np
import torch

from hirobot_low.configuration_flow_vla import FlowVLAConfig
from hirobot_low.data import image_tensor
from hirobot_low.modeling_flow_vla import FlowVLA

SETUPS = {"table_bussing (2 cameras, 7-D)": (("front", "wrist"), 7, 7),
          "sandwich (3 cameras, 14-D)": (("base", "left_wrist", "right_wrist"), 14, 14),
          "grocery (3 cameras, 16-D)": (("base", "left_wrist", "right_wrist"), 17, 16)}


LEROBOT_PYTHON = os.environ.get("HIROBOT_LEROBOT_PYTHON",
                                str(pathlib.Path(__file__).resolve().parents[1] / ".venv-lerobot" / "bin" / "python"))


def act_timings(cams: int, sdim: int, adim: int) -> dict:
    """threads -> (p50, p95, params) of LeRobot ACT, or {} when its venv is not there."""
    if not os.access(LEROBOT_PYTHON, os.X_OK):
        return {}
    out = subprocess.run([LEROBOT_PYTHON, str(pathlib.Path(__file__).with_name("lerobot_act_timing.py")),
                          "--cameras", str(cams), "--state", str(sdim), "--action", str(adim)],
                         capture_output=True, text=True, timeout=900)
    if out.returncode != 0:
        print(f"LeRobot ACT timing failed: {out.stderr.strip().splitlines()[-1] if out.stderr else out.returncode}")
        return {}
    rows = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    return {r["threads"]: r for r in rows}


def main(runs: int = 50) -> None:
    print(f"{'setup':<32} {'threads':>7} {'p50 ms':>7} {'p95 ms':>7} {'guided':>7} {'params':>8}   {'ACT p50':>8} {'ACT/ours':>8}")
    for name, (cams, sdim, adim) in SETUPS.items():
        cfg = FlowVLAConfig(cameras=cams, state_dim=sdim, action_dim=adim)
        model = FlowVLA(cfg).eval()
        raw = {c: np.random.default_rng(0).integers(0, 255, (224, 224, 3), dtype=np.uint8) for c in cams}
        act = act_timings(len(cams), sdim, adim)
        for threads in (1, 2):
            torch.set_num_threads(threads)
            times, guided = [], []
            for i in range(runs + 5):
                for guide, out in ((None, times), (torch.zeros(1, cfg.horizon, adim), guided)):
                    t0 = time.perf_counter()
                    batch = {"images": image_tensor(raw, cams, cfg.image_size), "text": torch.randn(1, 384),
                             "state": torch.zeros(1, sdim)}
                    model.predict_action_chunk(batch, guide=guide)
                    if i >= 5:
                        out.append((time.perf_counter() - t0) * 1000)
            ours = np.percentile(times, 50)
            line = (f"{name:<32} {threads:>7} {ours:>7.1f} {np.percentile(times, 95):>7.1f} {np.percentile(guided, 50):>7.1f} "
                    f"{sum(p.numel() for p in model.parameters()) / 1e6:>7.2f}M")
            if threads in act:
                line += f"   {act[threads]['p50_ms']:>8.1f} {act[threads]['p50_ms'] / ours:>8.2f}  (ACT {act[threads]['params'] / 1e6:.1f}M params)"
            print(line)
    print(f"peak memory (max RSS): {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    if not os.access(LEROBOT_PYTHON, os.X_OK):
        print(f"LeRobot ACT: not timed, no venv at {LEROBOT_PYTHON} (bash bench/setup_lerobot_venv.sh)")


if __name__ == "__main__":
    main()
