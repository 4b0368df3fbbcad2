"""Recovery demonstrations (DAgger-style): the policy acts, then the expert takes over and records.

Behaviour cloning only ever sees the expert's own states; once the policy strays (a reach that starts
toward the wrong object, a grasp a few centimetres off) it is somewhere no demo went. Here, for each
seed, the expert silently carries out a random number of plan steps, the trained policy then acts on
the next command for a random 0.3-2.5 s, and from the state it leaves the expert finishes the task
while the recorder runs: an ordinary demo episode (same bag format, ``prelude`` in its metadata) that
starts where the policy goes wrong. Train on both folders: ``--demos demos demos_recovery``.

  python -m hirobot_low.recovery --domain table_bussing --checkpoint checkpoints/low_table_bussing \\
      --seeds 0 300 --out demos_recovery
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

from hirobot_sim.episodes import episode_name, record_episode
from hirobot_sim.expert import plan, run_task
from hirobot_sim.world import CONTROL_HZ

from .evaluate import REPLAN_EVERY
from .policy import LowLevelRunner

POLICY_SECONDS = (0.3, 2.5)


def policy_prelude(runner: LowLevelRunner, rng: np.random.Generator, pick_share: float = 0.7):
    """A ``record_episode`` prelude: expert for a random prefix of the plan, then the policy for a while.
    Picks are chosen ``pick_share`` of the time (that is where the policy fails most)."""

    def prelude(world, spec):
        steps = plan(world.layout, spec)
        picks = [i for i, s in enumerate(steps) if s[1] == "pick"]
        others = [i for i, s in enumerate(steps) if s[1] in ("place", "drive")]
        pool = picks if (rng.random() < pick_share or not others) else others
        k = int(rng.choice(pool))
        stack: list = []
        run_task(world, spec, rng, primitive_prob=0.0, stop=k, stack=stack)
        seconds = float(rng.uniform(*POLICY_SECONDS))
        low, high = world.action_limits()
        left, executed = int(seconds * CONTROL_HZ), None
        while left > 0:
            actions, _ = runner.chunk(world.images(runner.cfg.cameras), world.state(), steps[k][0], executed=executed)
            executed = REPLAN_EVERY
            for a in actions[:min(REPLAN_EVERY, left)]:
                world.step(np.clip(a, low, high))
            left -= REPLAN_EVERY
        return k, stack, json.dumps({"plan_step": k, "command": steps[k][0], "policy_seconds": round(seconds, 2)})

    return prelude


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--domain", required=True)
    ap.add_argument("--checkpoint", required=True, help="the low-level policy whose mistakes to recover from")
    ap.add_argument("--seeds", type=int, nargs=2, default=(0, 300), metavar=("FIRST", "END"),
                    help="layouts FIRST..END-1 (the training seeds)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--round", type=int, default=0, help="DAgger round: seeds which step and how long the policy acts")
    args = ap.parse_args(argv)
    runner = LowLevelRunner(args.checkpoint)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = range(*args.seeds)
    ok = done = 0
    t0 = time.monotonic()
    for i, seed in enumerate(seeds):
        if (out / episode_name(args.domain, seed)).is_dir():  # resuming: this one is complete
            continue
        rng = np.random.default_rng([seed, 7] + ([args.round] if args.round else []))  # round 0: the first stream
        summary = record_episode(args.domain, seed, out, prelude=policy_prelude(runner, rng))
        ok, done = ok + summary["success"], done + 1
        rate = done / (time.monotonic() - t0)
        print(f"[{i + 1}/{len(seeds)}] seed {seed}: {'ok' if summary['success'] else 'failed'}  "
              f"({ok}/{done} recovered, {rate * 60:.1f} episodes/min, eta {(len(seeds) - i - 1) / rate / 60:.0f} min)",
              file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
