"""Paired comparisons of closed-loop results (closed_loop.py's JSONL), and what the wrong commands were.

Two sides, each a results file and a method, are matched on their episodes (domain, scenario, seed):
the same layout, words and low-level noise, so the per-episode difference removes most of the layouts'
spread. Per scenario and overall: the mean difference of IA and TP, its standard error, and how many
episodes each side did better in. A side may be the same method in another file (a rerun on new code
against the rows before it).

  python -m hirobot_high.compare eval/results.jsonl:hi_robot eval/results.jsonl:hi_robot_no_synth --domain grocery
  python -m hirobot_high.compare runs/new/results.jsonl:hi_robot old_results.jsonl:hi_robot --domain grocery
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import pathlib
import signal
import sys

import numpy as np

from hirobot_sim.expert import pick_label
from hirobot_sim.scene import sample_layout

from .intent import HOME

METRICS = {"IA": "ia", "TP": "progress"}


def read_rows(path) -> list[dict]:
    """Every row of a results file. ValueError, naming the line, for one that is not JSON."""
    rows = []
    for number, line in enumerate(pathlib.Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{number}: not a JSON row ({exc.msg}); a run cut off mid-write leaves "
                             "its last line so: delete it and resume the run") from None
    return rows


def load(path) -> list[dict]:
    """The finished episodes of a results file (rows that report an error are left out)."""
    return [row for row in read_rows(path) if "error" not in row]


def episodes(rows: list[dict], method: str, domain: str | None = None) -> dict[tuple, dict]:
    """(domain, scenario, seed) -> row, for one method."""
    return {(r["domain"], r["scenario"], r["seed"]): r for r in rows
            if r["method"] == method and (domain is None or r["domain"] == domain)}


def paired(a: dict[tuple, dict], b: dict[tuple, dict], metric: str, scenario: str | None = None) -> dict:
    """a minus b over the episodes both ran (and ``scenario``, if given) with a value of ``metric``
    ("ia" or "progress"): n, mean, se (the mean's standard error; None under 2 episodes), better
    (episodes where a is higher), worse."""
    diffs = [a[k][metric] - b[k][metric] for k in sorted(a.keys() & b.keys())
             if (scenario is None or k[1] == scenario) and a[k][metric] is not None and b[k][metric] is not None]
    d = np.asarray(diffs, float)
    return {"n": len(d), "mean": float(d.mean()) if len(d) else None,
            "se": float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else None,
            "better": int((d > 1e-9).sum()), "worse": int((d < -1e-9).sum())}


@functools.lru_cache(maxsize=None)
def _pick_labels(domain: str, seed: int) -> frozenset:
    layout = sample_layout(domain, seed)  # the objects, and a container the robot carries (the basket)
    return frozenset([pick_label(layout, o.id) for o in layout.objects]
                     + [f"pick up the {c.label}" for c in layout.containers if c.free])


def wrong_kind(domain: str, seed: int, prediction: dict) -> str:
    """What a wrong command was, as the eval's failures read: a pick of an object the layout does not
    have, a pick where another pick was due, a pick where none was, home too soon, or another skill."""
    command, expected = prediction["command"], prediction["expected"]
    if command.startswith("pick up"):
        if command not in _pick_labels(domain, seed):
            return "pick of an object not in the scene"
        if any(e.startswith("pick up") for e in expected):
            return "pick of another object than those due"
        return "pick where none was due"
    if command == HOME:
        return "home while something was due"
    return f"{command.split(' ')[0]} where another skill was due"


def wrong_commands(rows: dict[tuple, dict]) -> collections.Counter:
    """Counts of wrong_kind over every wrong high-level decision of the episodes."""
    return collections.Counter(wrong_kind(r["domain"], r["seed"], p)
                               for r in rows.values() for p in r.get("predictions", []) if not p["ok"])


def _cell(p: dict) -> str:
    if p["n"] == 0:
        return "n/a"
    se = "" if p["se"] is None else f" ± {p['se']:.3f}"
    return f"{p['mean']:+.3f}{se} ({p['better']}+ {p['worse']}-)"


def report(a: dict, b: dict, a_name: str, b_name: str) -> str:
    """Markdown: the paired differences per scenario and overall, then each side's wrong commands."""
    shared = a.keys() & b.keys()
    names = sorted({k[1] for k in shared})
    lines = [f"{a_name} minus {b_name}, paired over {len(shared)} episodes", "",
             "| scenario | episodes | IA | TP |", "|---|---|---|---|"]
    for scenario in [*names, None]:
        cells = {m: paired(a, b, key, scenario) for m, key in METRICS.items()}
        n = sum(1 for k in shared if scenario is None or k[1] == scenario)
        lines.append(f"| {scenario or 'all'} | {n} | {_cell(cells['IA'])} | {_cell(cells['TP'])} |")
    for name, side in ((a_name, a), (b_name, b)):
        rows = {k: side[k] for k in shared}
        decisions = sum(len(r.get("predictions", [])) for r in rows.values())
        lines += ["", f"{name}: wrong commands of {decisions} decisions", ""]
        lines += [f"- {kind}: {count}" for kind, count in wrong_commands(rows).most_common()] or ["- none"]
    return "\n".join(lines)


def _side(text: str) -> tuple[str, str]:
    path, sep, method = text.rpartition(":")
    if not sep or not path or not method:
        raise argparse.ArgumentTypeError(f"{text!r}: give a side as RESULTS.jsonl:METHOD")
    return path, method


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", type=_side, help="RESULTS.jsonl:METHOD")
    ap.add_argument("b", type=_side, help="RESULTS.jsonl:METHOD, subtracted")
    ap.add_argument("--domain", default=None, help="only this domain's episodes")
    args = ap.parse_args(argv)
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # piped into head: stop quietly, as a shell tool does
    sides = []
    for path, method in (args.a, args.b):
        try:
            rows = episodes(load(path), method, args.domain)
        except (OSError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        if not rows:
            print(f"error: {path} has no {method} episodes{f' in {args.domain}' if args.domain else ''}", file=sys.stderr)
            return 2
        sides.append(rows)
    if not sides[0].keys() & sides[1].keys():
        print("error: the two sides share no episode (domain, scenario, seed)", file=sys.stderr)
        return 2
    print(report(*sides, f"{args.a[0]}:{args.a[1]}", f"{args.b[0]}:{args.b[1]}"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
