"""Demo tools: generate a demo set in parallel (resumable), render an episode to MP4, snapshot scenes.

  demos generate --domain table_bussing --n 100 --out demos/ [--workers 2] [--first-seed 0]
  demos render demos/table_bussing_00003 --out episode.mp4
  demos snapshot --out docs/img
(also as `hirobot demos ...`)
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import pathlib
import sys
import time

import numpy as np

from .scene import DOMAINS


def _progress(done: int, total: int, ok: int, t0: float, final: bool = False) -> None:
    rate = done / max(time.monotonic() - t0, 1e-9)
    eta = (total - done) / rate if rate > 0 else 0.0
    bar = "#" * int(30 * done / max(total, 1))
    line = f"[{bar:<30}] {done}/{total} episodes, {ok} succeeded, {rate * 60:.1f}/min, eta {eta:.0f} s"
    if sys.stderr.isatty():
        print("\r" + line, end="\n" if final else "", file=sys.stderr, flush=True)
    elif final or done % 10 == 0:
        print(line, file=sys.stderr, flush=True)


def _generate_one(job):
    domain, seed, out, options = job
    os.environ.setdefault("MUJOCO_GL", "egl")
    from .episodes import record_episode
    try:
        return record_episode(domain, seed, out, **options)
    except Exception as exc:  # noqa: BLE001 - one bad episode must not stop the set
        return {"domain": domain, "seed": seed, "success": False, "error": f"{type(exc).__name__}: {exc}"}


def generate(domain: str, n: int, out: str, workers: int = 2, first_seed: int = 0, task: str | None = None,
             shuffle_order: bool = False, ready_before_picks: bool = False, drive_noise: float = 0.0,
             ready_before_drives: bool = False) -> list:
    """Generate episodes first_seed .. first_seed+n-1, skipping those already complete (resume).
    ``shuffle_order``: each demo takes its objects in a random order; ``ready_before_picks``: each pick
    starts from the start pose, and with ``ready_before_drives`` each drive; ``drive_noise``: the base's
    drives executed noisily (record_episode)."""
    from .episodes import episode_name

    out_dir = pathlib.Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    seeds = range(first_seed, first_seed + n)
    options = {"task": task, "shuffle_order": shuffle_order, "ready_before_picks": ready_before_picks,
               "drive_noise": drive_noise, **({"ready_before_drives": True} if ready_before_drives else {})}
    todo = [(domain, s, str(out_dir), options) for s in seeds if not (out_dir / episode_name(domain, s) / "metadata.yaml").is_file()]
    if len(todo) < n:
        print(f"resuming: {n - len(todo)} of {n} episodes already in {out_dir}", file=sys.stderr)
    results, ok, t0 = [], 0, time.monotonic()
    with mp.get_context("spawn").Pool(max(1, workers)) as pool:
        for r in pool.imap_unordered(_generate_one, todo):
            results.append(r)
            ok += bool(r.get("success"))
            _progress(len(results), len(todo), ok, t0, final=len(results) == len(todo))
    with open(out_dir / f"generation_{domain}.jsonl", "a") as log:
        for r in results:
            log.write(json.dumps(r) + "\n")
    return results


def render_episode(path: str, out: str, fps: int = 10) -> pathlib.Path:
    """An MP4 of every camera side by side with the current skill label overlaid."""
    import cv2

    from .episodes import load_episode

    ep = load_episode(path)
    frames = np.concatenate([ep.images[c] for c in ep.images], axis=2)  # (T_img, H, W * n, 3)
    out_path = pathlib.Path(out)
    writer = cv2.VideoWriter(str(out_path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (frames.shape[2], frames.shape[1] + 28))
    if not writer.isOpened():
        raise RuntimeError(f"cannot write video {out_path}")
    for frame, step in zip(frames, ep.image_steps):
        canvas = np.zeros((frame.shape[0] + 28, frame.shape[1], 3), np.uint8)
        canvas[28:] = frame[..., ::-1]
        cv2.putText(canvas, f"{step / 50:5.1f}s  {ep.labels[min(step, ep.num_steps - 1)]}", (6, 19),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        writer.write(canvas)
    writer.release()
    return out_path


def snapshot(out: str, seed: int = 0) -> list:
    """One PNG per domain with every camera, at a moment mid-task (for the README)."""
    import cv2

    from .expert import run_task
    from .tasks import make_task, tasks_for
    from .world import World

    out_dir = pathlib.Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for domain in DOMAINS:
        world = World(domain, seed)
        spec = make_task(world.layout, tasks_for(world.layout)[0])
        grabbed = []

        def on_step(action, label, world=world, grabbed=grabbed):
            if not grabbed and label.startswith("put") and world.held.count(None) < len(world.held):
                grabbed.append(np.concatenate([world.render(c) for c in world.layout.cameras], axis=1))
        run_task(world, spec, on_step=on_step, primitive_prob=0.0)
        path = out_dir / f"{domain}.png"
        cv2.imwrite(str(path), cv2.cvtColor(grabbed[0] if grabbed else np.concatenate(
            [world.render(c) for c in world.layout.cameras], axis=1), cv2.COLOR_RGB2BGR))
        world.close()
        paths.append(path)
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="demos", description="Generate, render and inspect demonstration episodes.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="record N expert episodes (parallel, resumable)")
    g.add_argument("--domain", choices=DOMAINS, required=True)
    g.add_argument("--n", type=int, default=100)
    g.add_argument("--out", default="demos")
    g.add_argument("--workers", type=int, default=2)
    g.add_argument("--first-seed", type=int, default=0)
    g.add_argument("--task", help="one task for every episode (default: cycle through the domain's tasks)")
    g.add_argument("--shuffle-order", action="store_true",
                   help="the objects in a random order per episode, not the plan's farthest first (keep such "
                        "demos in their own folder: a resume does not tell them apart)")
    g.add_argument("--ready-before-picks", action="store_true",
                   help="every pick starts from the start pose, reached by a scripted joint move (labelled "
                        "'go back to home position'), as the low level's runner starts one (own folder too)")
    g.add_argument("--ready-before-drives", action="store_true",
                   help="every drive starts from the start pose too, as the low level's runner starts one (own folder too)")
    g.add_argument("--drive-noise", type=float, default=0.0, metavar="RAD_S",
                   help="the base's drives executed with this much correlated turn-rate noise while the clean "
                        "commands are recorded (DART: demos of coming back from an overshoot; own folder too)")
    r = sub.add_parser("render", help="render an episode to MP4 with the skill label overlaid")
    r.add_argument("episode")
    r.add_argument("--out", required=True)
    s = sub.add_parser("snapshot", help="a PNG of each domain from each camera")
    s.add_argument("--out", default="docs/img")
    args = ap.parse_args(argv)
    if args.cmd == "generate":
        results = generate(args.domain, args.n, args.out, args.workers, args.first_seed, args.task, args.shuffle_order,
                           args.ready_before_picks, args.drive_noise, args.ready_before_drives)
        errors = [r for r in results if "error" in r]
        for r in errors[:5]:
            print(f"seed {r['seed']}: {r['error']}", file=sys.stderr)
        done = sum(bool(r.get("success")) for r in results)
        print(f"{args.domain}: {done}/{len(results)} new episodes succeeded")
        return 0 if not errors else 1
    if args.cmd == "render":
        print(render_episode(args.episode, args.out))
        return 0
    for p in snapshot(args.out):
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
