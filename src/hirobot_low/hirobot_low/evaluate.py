"""Closed-loop skill evaluation of the low-level policy with an oracle high level.

For held-out seeds (layouts never seen in training: training uses seeds 0..N-1, evaluation 1000+), the
scripted task plan issues each atomic command in turn, like the paper's "expert human" high level;
the policy executes it (a chunk every 0.1 s, receding horizon, each guided by the last) until the
skill's goal holds or its time runs out, then the next command follows. Reports per-skill success and whole-task progress.
``--shuffle-order`` gives the objects in a random order instead of the plan's (farthest first, as in
every demo): a high level may ask for any remaining object, so this measures whether the policy
follows the command rather than the demos' habit.

  python -m hirobot_low.evaluate --domain table_bussing --checkpoint checkpoints/low_table_bussing --episodes 20
"""

from __future__ import annotations

import argparse
import collections
import json
import sys

import numpy as np
import torch

from hirobot_sim.expert import base_at, plan
from hirobot_sim.tasks import make_task, score_world, tasks_for
from hirobot_sim.world import CONTROL_HZ, World

from .policy import LowLevelRunner

REPLAN_EVERY = 5            # control steps executed from each chunk (0.1 s at 50 Hz: the node's 10 Hz)
TIME_LIMIT = {"pick": 5.0, "place": 4.0, "drive": 8.0, "home": 3.0}
PICK_ATTEMPTS = 2


def skill_done(world: World, step: tuple) -> bool:
    kind = step[1]
    if kind == "pick":
        return step[2] in world.held
    if kind == "place":
        obj, dest = step[2], step[3]
        return obj not in world.held and (world.in_container(obj, dest) if obj != "basket" else world.in_container("basket", dest))
    if kind == "drive":
        return base_at(world, step[2])
    return False  # home: runs its time


def _what(world: World, step: tuple) -> str:
    """What a skill is about, for the per-skill table: the object kind, and where it goes."""
    kind = step[1]
    if kind not in ("pick", "place"):
        return step[0]
    what = "basket" if step[2] == "basket" else world.layout.object(step[2]).kind
    return what if kind == "pick" else f"{what} -> {step[3].replace('_', ' ')}"


def _execute(runner: LowLevelRunner, world: World, step: tuple, time_scale: float) -> bool:
    """Let the policy act on one command until its goal holds or its time is up."""
    steps_left = max(1, int(TIME_LIMIT[step[1]] * time_scale * CONTROL_HZ))
    low, high = world.action_limits()
    executed = None  # the first chunk of a command starts fresh, the next continue it
    while steps_left > 0:
        actions, _ = runner.chunk(world.images(runner.cfg.cameras), world.state(), step[0], executed=executed)
        executed = REPLAN_EVERY
        for a in actions[:REPLAN_EVERY]:
            world.step(np.clip(a, low, high))
            steps_left -= 1
            if skill_done(world, step):
                return True
    return False


def shuffled(steps: list, rng: np.random.Generator) -> list:
    """The plan with each run of independent (pick, place) pairs in a random order; bread and the basket
    keep their places (a sandwich starts and ends with bread, the basket follows the shopping)."""
    out, run = [], []

    def flush():
        for i in rng.permutation(len(run)):
            out.extend(run[i])
        run.clear()

    i = 0
    while i < len(steps):
        step = steps[i]
        if step[1] == "pick" and i + 1 < len(steps) and steps[i + 1][1] == "place" and step[2] != "basket" \
                and "bread" not in step[0]:
            run.append([step, steps[i + 1]])
            i += 2
            continue
        flush()
        out.append(step)
        i += 1
    flush()
    return out


def run_episode(runner: LowLevelRunner, domain: str, seed: int, task: str | None = None,
                time_scale: float = 1.0, shuffle_order: bool = False) -> dict:
    """One held-out episode under oracle commands; ``time_scale`` shortens every skill's time limit.
    The flow's noise is seeded by the episode's seed, so a rerun repeats it."""
    torch.manual_seed(seed)
    world = World(domain, seed)
    names = tasks_for(world.layout)
    task = task or names[seed % len(names)]
    spec = make_task(world.layout, task)
    steps = plan(world.layout, spec)
    if shuffle_order:
        steps = shuffled(steps, np.random.default_rng(seed))
    skills = []
    failed_pick = None
    for step in steps:
        label, kind = step[0], step[1]
        if kind == "place" and step[2] == failed_pick:
            skills.append({"label": label, "kind": kind, "what": _what(world, step), "success": False, "skipped": True})
            continue
        # like a person commanding the robot, the oracle repeats a pick that did not take
        for _ in range(PICK_ATTEMPTS if kind == "pick" else 1):
            done = _execute(runner, world, step, time_scale)
            if done:
                break
        done = done or kind == "home"
        failed_pick = step[2] if kind == "pick" and not done else None
        skills.append({"label": label, "kind": kind, "what": _what(world, step), "success": bool(done)})
    result = score_world(spec, world)
    world.close()
    return {"seed": seed, "task": task, "progress": result.progress, "violations": len(result.violations),
            "skills": skills}


def summarize(episodes: list) -> dict:
    per_kind = collections.defaultdict(lambda: [0, 0])
    per_label = collections.defaultdict(lambda: [0, 0])
    for ep in episodes:
        for s in ep["skills"]:
            if s["kind"] == "home":
                continue
            per_kind[s["kind"]][0] += s["success"]
            per_kind[s["kind"]][1] += 1
            per_label[f"{s['kind']}: {s['what']}"][0] += s["success"]
            per_label[f"{s['kind']}: {s['what']}"][1] += 1
    return {"task_progress": float(np.mean([e["progress"] for e in episodes])),
            "violations": int(sum(e["violations"] for e in episodes)),
            "per_skill_kind": {k: v[0] / v[1] for k, v in per_kind.items()},
            "per_skill": {k: f"{v[0]}/{v[1]}" for k, v in sorted(per_label.items())}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--domain", required=True)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=1000)
    ap.add_argument("--shuffle-order", action="store_true", help="objects in a random order, not the plan's")
    ap.add_argument("--out", help="write per-episode results and the summary as JSON here")
    args = ap.parse_args(argv)
    runner = LowLevelRunner(args.checkpoint)
    episodes = []
    for i, seed in enumerate(range(args.first_seed, args.first_seed + args.episodes)):
        episodes.append(run_episode(runner, args.domain, seed, shuffle_order=args.shuffle_order))
        ok = sum(s["success"] for s in episodes[-1]["skills"])
        print(f"[{i + 1}/{args.episodes}] seed {seed} {episodes[-1]['task']}: progress {episodes[-1]['progress']:.2f}, "
              f"skills {ok}/{len(episodes[-1]['skills'])}", file=sys.stderr, flush=True)
    summary = summarize(episodes)
    print(json.dumps(summary, indent=2))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"summary": summary, "episodes": episodes}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
