"""Simulation speed per domain: real-time factor of physics alone and with every camera at 10 Hz,
and demo generation throughput (expert + rendering + MCAP writing), one process.

  source scripts/env.bash && python bench/bench_sim.py [--episodes 3]

Generation with N worker processes scales about linearly up to the core count (`hirobot demos generate
--workers N` prints its own rate).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time

import numpy as np

from hirobot_sim.episodes import record_episode
from hirobot_sim.scene import DOMAINS
from hirobot_sim.world import CONTROL_HZ, World


def rtf(domain: str, seconds: float, cameras: bool) -> float:
    world = World(domain, 0)
    hold = world.hold_action()
    steps = int(seconds * CONTROL_HZ)
    t0 = time.perf_counter()
    for k in range(steps):
        world.step(hold)
        if cameras and k % (CONTROL_HZ // 10) == 0:
            world.images()
    wall = time.perf_counter() - t0
    world.close()
    return seconds / wall


def generation(domain: str, episodes: int) -> tuple[float, float]:
    out = tempfile.mkdtemp(prefix="hirobot-bench-sim-")
    try:
        sim_s, t0 = 0.0, time.perf_counter()
        for seed in range(episodes):
            sim_s += record_episode(domain, 1000 + seed, out)["steps"] / CONTROL_HZ
        wall = time.perf_counter() - t0
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return episodes / wall * 60, sim_s / wall


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=3)
    args = ap.parse_args()
    print(f"{'domain':<14} {'RTF physics':>11} {'RTF +cameras@10Hz':>18} {'episodes/min':>13} {'sim s per wall s':>17}")
    for d in DOMAINS:
        per_min, speed = generation(d, args.episodes)
        print(f"{d:<14} {rtf(d, 10.0, False):>11.1f} {rtf(d, 10.0, True):>18.1f} {per_min:>13.1f} {speed:>17.2f}")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
