"""Closed-loop skill evaluation of the low-level policy with an oracle high level.

For held-out seeds (layouts never seen in training: training uses seeds 0..N-1, evaluation 1000+), the
scripted task plan issues each atomic command in turn, like the paper's "expert human" high level;
the policy executes it (a chunk every 0.1 s, receding horizon, each guided by the last) until the
skill's goal holds or its time runs out, then the next command follows. Reports per-skill success and whole-task progress.
Picks start from the ready pose as in the node (``LowLevelRunner``; ``--no-ready-pose``: the policy from wherever it is).
``--shuffle-order`` gives the objects in a random order instead of the plan's (farthest first, as in
every demo): a high level may ask for any remaining object, so this measures whether the policy
follows the command rather than the demos' habit. ``--head-error`` runs no episode: it reads the
policy's grounding, where its target head puts each object of the layouts (``target_head_estimates``).
``--true-goal`` feeds the expert each pick's and place's true point in place of that estimate: what
it still misses is the arms', not the eyes'.

  python -m hirobot_low.evaluate --domain table_bussing --checkpoint checkpoints/low_table_bussing --episodes 20 \\
      --workers 2 --out eval_heldout.json
"""

from __future__ import annotations

import argparse
import collections
import json
import multiprocessing
import os
import pathlib
import sys
import time

import numpy as np
import torch

from hirobot_common.checkpoint import weights_digest
from hirobot_sim.expert import HOME_STEP, SHELF_STOP, base_at, pick_label, plan, shuffled_plan
from hirobot_sim.scene import arm_joint_dims, from_base_frame, sample_layout
from hirobot_sim.tasks import make_task, score_world, tasks_for
from hirobot_sim.world import CONTROL_HZ, World

from .data import in_policy_frame
from .policy import LowLevelRunner

REPLAN_EVERY = 5            # control steps executed from each chunk (0.1 s at 50 Hz: the node's 10 Hz)
# Each skill gets about twice the scripted expert's time to its goal: a pick 2.2 s, a put 1.9 s, home 1.2 s,
# the drive from the shelf to the table 5.8 s to the stop's tolerance (8 s before, 1.4x, while the expert's
# own noisy demos of that drive take 8.7 s median: README)
TIME_LIMIT = {"pick": 5.0, "place": 4.0, "drive": 12.0, "home": 3.0}
PICK_ATTEMPTS = 2
# A pick is over once its object is held and lifted this far, as its demo segment ends (grasp, then lift):
# switching at the grasp's first instant handed the next command a half-closed gripper on an object
# still down, a state no put's demo starts from (docs/experiments.md)
PICK_LIFT_M = 0.03
# A drive is over once its base stands at its stop as the expert's drives end (it stops within 1 cm and
# 0.01 rad; the demos' segments end within 2 cm): handing over at the first instant inside the stop's
# tolerance (base_at: 5 cm, 0.1 rad) started every pick at the shelf from a base 5 cm short of it and still
# turning, a state no pick's demo starts from (docs/experiments.md). One inside the tolerance when its time
# runs out counts.
DRIVE_DONE_M, DRIVE_DONE_RAD = 0.025, 0.02


def skill_done(world: World, step: tuple, start_z: float | None = None) -> bool:
    """Whether a skill's goal holds: a pick's object held (and, given its height at the skill's start
    ``start_z``, lifted PICK_LIFT_M above it), a place's object let go in its destination, a drive's
    base settled at its stop (DRIVE_DONE_M, DRIVE_DONE_RAD); home never (it runs its time)."""
    kind = step[1]
    if kind == "pick":
        return step[2] in world.held and (start_z is None or world.position(step[2])[2] >= start_z + PICK_LIFT_M)
    if kind == "place":
        obj, dest = step[2], step[3]
        return obj not in world.held and (world.in_container(obj, dest) if obj != "basket" else world.in_container("basket", dest))
    if kind == "drive":
        return base_at(world, step[2], DRIVE_DONE_M, DRIVE_DONE_RAD)
    return False  # home: runs its time


def _what(world: World, step: tuple) -> str:
    """What a skill is about, for the per-skill table: the object kind, and where it goes."""
    kind = step[1]
    if kind not in ("pick", "place"):
        return step[0]
    what = "basket" if step[2] == "basket" else world.layout.object(step[2]).kind
    return what if kind == "pick" else f"{what} -> {step[3].replace('_', ' ')}"


def true_point(world: World, step: tuple) -> np.ndarray | None:
    """The world point a skill is about, as training's targets have it (data.step_targets): a pick's
    object where it lies now, a place's destination (the basket where the base carries it); None for
    the others (drives, home, the basket's own pick and put)."""
    if step[1] not in ("pick", "place") or step[2] == "basket":
        return None
    if step[1] == "pick":
        return np.array(world.position(step[2]), np.float64)
    c = world.layout.container(step[3])
    if not c.free:
        return np.array(c.pos, np.float64)
    return np.array([*from_base_frame(c.pos[0], c.pos[1], world.base_pose()), c.pos[2]])


def _execute(runner: LowLevelRunner, world: World, step: tuple, time_scale: float, use_true_goal: bool = False) -> bool:
    """Let the policy act on one command until its goal holds or its time is up. ``use_true_goal``: the
    expert is conditioned on the skill's true point (taken at its start, as training's) instead of its
    target head's estimate."""
    steps_left = max(1, int(TIME_LIMIT[step[1]] * time_scale * CONTROL_HZ))
    low, high = world.action_limits()
    executed = None  # the first chunk of a command starts fresh, the next continue it
    point = true_point(world, step) if use_true_goal else None
    start_z = float(world.position(step[2])[2]) if step[1] == "pick" else None
    while steps_left > 0:
        state = world.state()
        goal = None if point is None else in_policy_frame(point, state)
        actions, _ = runner.chunk(world.images(runner.cfg.cameras), state, step[0], executed=executed, goal=goal)
        executed = REPLAN_EVERY
        for a in actions[:REPLAN_EVERY]:
            world.step(np.clip(a, low, high))
            steps_left -= 1
            if skill_done(world, step, start_z):
                return True
    # held but not yet lifted, or at the stop but not yet settled on it, at the end: it took all the same
    return step[1] == "pick" and step[2] in world.held or step[1] == "drive" and base_at(world, step[2])


def run_episode(runner: LowLevelRunner, domain: str, seed: int, task: str | None = None,
                time_scale: float = 1.0, shuffle_order: bool = False, home_between_attempts: bool = False,
                home_before_picks: bool = False, true_goal: bool = False) -> dict:
    """One held-out episode under oracle commands; ``time_scale`` shortens every skill's time limit.
    ``home_between_attempts``: a missed pick is retried after "go back to home position" (from the
    pose the demos start a pick from), not from where the miss left the arm. ``home_before_picks``:
    every pick, first attempts too, starts from there (the episode's first starts there anyway).
    ``true_goal``: picks and places conditioned on their true point (``true_point``), not the head's.
    The flow's noise is seeded by the episode's seed, so a rerun repeats it."""
    torch.manual_seed(seed)
    world = World(domain, seed)
    names = tasks_for(world.layout)
    task = task or names[seed % len(names)]
    spec = make_task(world.layout, task)
    steps = plan(world.layout, spec)
    if shuffle_order:
        steps = shuffled_plan(steps, np.random.default_rng(seed))
    skills = []
    failed_pick = None
    for step in steps:
        label, kind = step[0], step[1]
        if kind == "place" and step[2] == failed_pick:
            skills.append({"label": label, "kind": kind, "what": _what(world, step), "success": False, "skipped": True})
            continue
        # like a person commanding the robot, the oracle repeats a pick that did not take
        for attempt in range(PICK_ATTEMPTS if kind == "pick" else 1):
            if attempt and home_between_attempts or home_before_picks and kind == "pick" and (attempt or skills):
                _execute(runner, world, HOME_STEP, time_scale)
            done = _execute(runner, world, step, time_scale, true_goal)
            if done:
                break
        done = done or kind == "home"
        failed_pick = step[2] if kind == "pick" and not done else None
        skills.append({"label": label, "kind": kind, "what": _what(world, step), "success": bool(done)})
    result = score_world(spec, world)
    seconds = round(float(world.data.time), 2)
    world.close()
    return {"seed": seed, "task": task, "progress": result.progress, "violations": len(result.violations),
            "skills": skills, "sim_seconds": seconds}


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


_runner: LowLevelRunner | None = None  # one per worker process, built once (pool initializer)


def _start_worker(checkpoint: str, ready_pose: bool = True, base_hold: bool = True) -> None:
    global _runner
    _runner = LowLevelRunner(checkpoint, ready_pose=ready_pose, pick_retry_s=0,  # it times its own attempts
                             base_hold=base_hold)


def _job(args):
    domain, seed, protocol = args
    return run_episode(_runner, domain, seed, **protocol)


def read_results(path: pathlib.Path, run: dict) -> list:
    """The episodes already in an ``--out`` file of this same run (checkpoint and its weights, domain, protocol), to
    resume; [] when there is none. ValueError for a file of another run or not one of ours."""
    if not path.exists():
        return []
    try:
        done = json.loads(path.read_text())
        episodes, recorded = done["episodes"], done.get("run")
        if not all(isinstance(ep, dict) and {"seed", "progress", "skills"} <= ep.keys() for ep in episodes):
            raise ValueError("an episode without its seed, progress or skills")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not a low-level evaluation result ({exc}); move it away or pick another --out") from None
    if recorded != run:
        raise ValueError(f"{path} holds another run ({recorded}, this one is {run}): resuming it would mix "
                         "the two; pick another --out")
    return episodes


def write_results(path: pathlib.Path, run: dict, episodes: list) -> dict:
    """Rewrite ``path`` whole (atomically) with the episodes so far, in seed order, and their summary
    (over every episode in the file: a resumed run with more seeds adds to it)."""
    episodes = sorted(episodes, key=lambda ep: ep["seed"])
    summary = summarize(episodes)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps({"summary": summary, "run": run, "episodes": episodes}, indent=2))
    os.replace(tmp, path)
    return summary


def target_head_estimates(runner: LowLevelRunner, domain: str, seed: int) -> list[dict]:
    """Where the policy's target head puts each object under its pick command, every arm at the ready
    pose (where the runner starts a pick; a mobile base at the shelf stop, where its drive there ends)
    and the scene settled: one row per pick label, {"label", "estimate": (x, y), "objects": [(x, y) of
    each object the label names]}, in m, world frame. A pick's grip ends near that estimate
    (docs/experiments.md), so this reads the policy's grounding without running it."""
    if runner.ready is None:
        raise ValueError("the checkpoint has no ready_state: there is no ready pose to read the head at")
    world = World(domain, seed)
    try:
        if world.layout.mobile:  # the ready state stands the base at home; the items are picked at the shelf
            world.set_base_pose(*SHELF_STOP)
        for arm in range(len(world.arms)):
            world.set_arm_configuration(arm, runner.ready[arm_joint_dims(arm)])
        world.settle(0.3)
        images = world.images(runner.cfg.cameras)
        state = world.state()[: runner.cfg.state_dim]
        named = collections.defaultdict(list)  # sandwich's two slices share one label
        for obj in world.layout.objects:
            named[pick_label(world.layout, obj.id)].append(tuple(float(v) for v in world.position(obj.id)[:2]))
        rows = []
        for label, objects in named.items():
            with torch.no_grad():
                where = runner.model.encode_prefix(runner.batch(images, state, label), with_tokens=True)[3][0]
            x, y = where.numpy()[:2] / 10.0  # 0.1 m units; a mobile base's own frame
            if world.layout.mobile:
                x, y = from_base_frame(x, y, world.base_pose())
            rows.append({"label": label, "estimate": (float(x), float(y)), "objects": objects})
        return rows
    finally:
        world.close()


def head_error_summary(rows: list[dict]) -> dict:
    """The x-y error of target_head_estimates' rows (to the nearest object a label names), in cm."""
    err = 100 * np.array([min(np.hypot(*np.subtract(r["estimate"], o)) for o in r["objects"]) for r in rows])
    return {"objects": len(err), "median_cm": float(np.median(err)), "mean_cm": float(err.mean()),
            "p90_cm": float(np.percentile(err, 90)), "under_4.5cm": float(np.mean(err < 4.5))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--domain", required=True)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=1000)
    ap.add_argument("--shuffle-order", action="store_true", help="objects in a random order, not the plan's")
    ap.add_argument("--time-scale", type=float, default=1.0, help="shortens every skill's time limit (smoke runs)")
    ap.add_argument("--home-between-attempts", action="store_true",
                    help="retry a missed pick from the home pose, not from where the miss left the arm")
    ap.add_argument("--home-before-picks", action="store_true",
                    help="send the arm home before every pick (the demos go from a put straight to the next pick)")
    ap.add_argument("--no-base-hold", action="store_true",
                    help="a mobile base moves as the policy says in arm skills too (policy.BASE_HOLD_COMMANDS)")
    ap.add_argument("--no-ready-pose", action="store_true",
                    help="no scripted move to the ready pose before picks: every command is the learned policy's")
    ap.add_argument("--true-goal", action="store_true",
                    help="a diagnostic: the expert conditioned on each pick's and place's true point in place of its "
                         "target head's estimate, so what is left to miss is the arms'")
    ap.add_argument("--workers", type=int, default=1, help="episodes run in this many processes, one torch thread each")
    ap.add_argument("--head-error", action="store_true",
                    help="run no episode: the target head's x-y error at the ready pose (a mobile base at the shelf stop) on the --episodes layouts")
    ap.add_argument("--out", help="per-episode results and the summary as JSON, rewritten after every episode; "
                                  "an interrupted run given the same --out resumes")
    args = ap.parse_args(argv)
    if args.head_error:
        runner = LowLevelRunner(args.checkpoint)
        try:
            rows = [r for s in range(args.first_seed, args.first_seed + args.episodes)
                    for r in target_head_estimates(runner, args.domain, s)]
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(json.dumps(head_error_summary(rows), indent=2))
        return 0
    # a missing or mismatched checkpoint fails here, before any worker starts
    probe = LowLevelRunner(args.checkpoint, ready_pose=not args.no_ready_pose, base_hold=not args.no_base_hold)
    ready = probe.ready is not None
    weights = weights_digest(args.checkpoint)
    protocol = {"shuffle_order": args.shuffle_order, "time_scale": args.time_scale}
    if args.home_between_attempts:  # recorded only where used: files from before it resume
        protocol["home_between_attempts"] = True
    if args.home_before_picks:
        protocol["home_before_picks"] = True
    if args.true_goal:
        protocol["true_goal"] = True
    run = {"domain": args.domain, "checkpoint": str(pathlib.Path(args.checkpoint).resolve()), "weights": weights,
           **protocol}
    if ready:  # recorded only where used: files from before it resume
        run["ready_pose"] = True
    run["pick_lift_m"] = PICK_LIFT_M  # picks ended at the grasp before: those files are another protocol
    if sample_layout(args.domain, args.first_seed).mobile:  # a domain with drives: the limit they had, where they end
        run["drive_limit_s"] = TIME_LIMIT["drive"]
        run["drive_done"] = [DRIVE_DONE_M, DRIVE_DONE_RAD]
    for recorded in ("base_hold", "ready_before_drives"):  # only where used: files from before them resume
        if probe.execution.get(recorded):
            run[recorded] = True
    out = pathlib.Path(args.out) if args.out else None
    try:
        episodes = read_results(out, run) if out else []
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    seeds = range(args.first_seed, args.first_seed + args.episodes)
    have = {ep["seed"] for ep in episodes}
    jobs = [(args.domain, s, protocol) for s in seeds if s not in have]
    if have:
        print(f"resuming {out}: {len(have)} episodes there, {len(jobs)} to run", file=sys.stderr)
    t0 = time.monotonic()
    with multiprocessing.get_context("spawn").Pool(max(1, args.workers), _start_worker,
                                                 (args.checkpoint, not args.no_ready_pose, not args.no_base_hold)) as pool:
        for i, ep in enumerate(pool.imap_unordered(_job, jobs), 1):
            episodes.append(ep)
            if out:
                write_results(out, run, episodes)
            ok = sum(s["success"] for s in ep["skills"])
            eta = (len(jobs) - i) * (time.monotonic() - t0) / i / 60
            print(f"[{i}/{len(jobs)}] seed {ep['seed']} {ep['task']}: progress {ep['progress']:.2f}, "
                  f"skills {ok}/{len(ep['skills'])}  eta {eta:.0f} min", file=sys.stderr, flush=True)
    print(json.dumps(write_results(out, run, episodes) if out else summarize(episodes), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
