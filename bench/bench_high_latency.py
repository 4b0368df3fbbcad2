"""High-level latency, like the paper's latency table, on this CPU (1 torch thread).

  source scripts/env.bash && python bench/bench_high_latency.py [--checkpoint checkpoints/high] [--n 30]

1. In process: prefill (image + conversation -> KV cache), per-token decode, time to the command
   (the low level can act: after the utterance, which binds it, so the whole answer), over held-out-style turns;
   the utterance searched inside p_gen's replies (what the node does) and, for comparison, free.
2. Across processes: the robot bridge (camera) and the high_level node run as their own processes;
   this process publishes interjections on /hirobot/interjection and times the arrival of the
   Command they trigger (trigger == INTERJECTION): interjection -> new Command, p50/p95.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
WORDS = ["don't touch the white bowl", "that's not trash", "leave the rest", "ok, continue", "also the blue plastic cup",
         "wait", "hold on a moment", "keep going", "skip the spoon", "thanks, please carry on"]


def in_process(checkpoint: str, n: int, constrain_utterances: bool = True) -> None:
    from hirobot_high.policy import HighLevelRunner
    from hirobot_sim.world import World

    runner = HighLevelRunner(checkpoint, "table_bussing", threads=1, constrain_utterances=constrain_utterances)
    world = World("table_bussing", 1004)
    image, state = world.render("front"), world.state()
    rows = []
    for i in range(n + 3):
        turns = [["user", "clean up the table"], ["robot", "Sure, I'll clean up the table."],
                 ["command", "pick up the black spoon"], ["user", WORDS[i % len(WORDS)]]]
        d = runner.decide(image, turns, state=state)
        if i >= 3:  # warm-up
            tokens = d.command_tokens + d.utterance_tokens
            rows.append((d.prefill_s, (d.total_s - d.prefill_s) / max(tokens, 1), d.command_s, d.total_s, tokens))
    a = np.array(rows) * [1000, 1000, 1000, 1000, 1]
    for name, col in (("prefill", 0), ("per decoded token", 1), ("to the command", 2), ("whole answer", 3)):
        print(f"  {name:18s} p50 {np.percentile(a[:, col], 50):6.1f} ms   p95 {np.percentile(a[:, col], 95):6.1f} ms")
    print(f"  tokens per answer  {a[:, 4].mean():.1f} (command + utterance, with their [SEP])")


def across_processes(checkpoint: str, n: int) -> None:
    import rclpy
    from std_msgs.msg import String

    from hirobot_bringup.launcher import executable_path
    from hirobot_common.ros_util import ros_context
    from hirobot_msgs.msg import Command

    env = dict(os.environ)
    procs = [subprocess.Popen([str(executable_path("hirobot_sim", "robot_bridge")), "--ros-args", "-p", "seed:=1004"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env),
             subprocess.Popen([str(executable_path("hirobot_high", "high_level")), "--ros-args",
                               "-p", f"checkpoint:={checkpoint}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    latencies = []
    try:
        with ros_context():
            node = rclpy.create_node("bench_high_latency")
            sent: dict[str, int] = {}

            def on_command(msg):
                if msg.trigger == Command.TRIGGER_INTERJECTION and msg.user_text in sent:
                    latencies.append((time.time_ns() - sent.pop(msg.user_text)) / 1e6)

            node.create_subscription(Command, "/hirobot/command", on_command, 50)
            pub = node.create_publisher(String, "/hirobot/prompt", 10)
            inter = node.create_publisher(String, "/hirobot/interjection", 10)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and (pub.get_subscription_count() < 1 or inter.get_subscription_count() < 1):
                rclpy.spin_once(node, timeout_sec=0.1)
            time.sleep(2.0)
            pub.publish(String(data="clean up the table"))
            end = time.monotonic() + 3
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.05)
            for i in range(n):
                words = f"{WORDS[i % len(WORDS)]}"
                if i >= len(WORDS):
                    words += " " + "please " * (i // len(WORDS))  # distinct text per message
                sent[words.strip()] = time.time_ns()
                inter.publish(String(data=words.strip()))
                end = time.monotonic() + 1.3  # between the periodic re-plans' phases
                while time.monotonic() < end:
                    rclpy.spin_once(node, timeout_sec=0.01)
            node.destroy_node()
    finally:
        for p in procs:
            p.terminate()
            p.wait(timeout=20)
    lat = np.array(latencies)
    print(f"  interjection -> new Command: p50 {np.percentile(lat, 50):.1f} ms, p95 {np.percentile(lat, 95):.1f} ms, "
          f"max {lat.max():.1f} ms ({len(lat)}/{n} interjections)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "high"))
    ap.add_argument("--n", type=int, default=30)
    args = ap.parse_args()
    print("high level, in process (1 thread), utterance searched inside p_gen's replies (beam 4):")
    in_process(args.checkpoint, args.n)
    print("high level, in process (1 thread), utterance decoded free (greedy):")
    in_process(args.checkpoint, args.n, constrain_utterances=False)
    print("high level, across processes (bridge camera -> high_level node; this process talks and listens):")
    across_processes(args.checkpoint, args.n)
    return 0


if __name__ == "__main__":
    sys.exit(main())
