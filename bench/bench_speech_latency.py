"""Speech latency on this CPU.

  source scripts/env.bash && python bench/bench_speech_latency.py [--n 12]

1. Text to speech: espeak-ng synthesis time of a short robot sentence (in process).
2. Speech to text across processes: this process plays espeak-ng phrases in real time as
   /hirobot/audio/in blocks; the speech_to_text node (its own process) cuts them with its VAD
   (500 ms of quiet ends an utterance) and publishes /hirobot/interjection. Latency = arrival of the
   interjection - the moment the last speech sample was sent ("end of speech").
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np

PHRASES = ["that's not trash", "leave the rest", "don't touch the white bowl", "ok, continue", "hold on",
           "clean up only the trash"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=12)
    args = ap.parse_args()
    import rclpy
    from std_msgs.msg import String

    from hirobot_bringup.launcher import executable_path
    from hirobot_common.ros_util import ros_context
    from hirobot_msgs.msg import AudioChunk
    from hirobot_speech.audio import RATE
    from hirobot_speech.tts import EspeakEngine

    tts = EspeakEngine()
    times = []
    for _ in range(10):
        t = time.perf_counter()
        tts.synthesize("Ok, I'll leave the bowl.")
        times.append((time.perf_counter() - t) * 1000)
    print(f"text to speech (espeak-ng, 'Ok, I'll leave the bowl.'): p50 {np.percentile(times, 50):.0f} ms, "
          f"p95 {np.percentile(times, 95):.0f} ms")

    node_proc = subprocess.Popen([str(executable_path("hirobot_speech", "speech_to_text")), "--ros-args",
                                  "-p", "domain:=table_bussing", "-p", "seed:=1004"],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    latencies, heard = [], []
    try:
        with ros_context():
            node = rclpy.create_node("bench_speech")
            arrivals = []
            node.create_subscription(String, "/hirobot/interjection",
                                     lambda m: arrivals.append((time.monotonic(), m.data)), 10)
            pub = node.create_publisher(AudioChunk, "/hirobot/audio/in", 100)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and pub.get_subscription_count() < 1:
                rclpy.spin_once(node, timeout_sec=0.1)
            time.sleep(6.0)  # the node builds its recognizer
            rng = np.random.default_rng(0)
            block = RATE // 10
            for i in range(args.n):
                speech = tts.synthesize(PHRASES[i % len(PHRASES)])
                audio = np.concatenate([speech, rng.normal(0, 30, int(2.0 * RATE)).astype(np.int16)])
                start, end_of_speech = time.monotonic(), None
                before = len(arrivals)
                for j in range(0, len(audio), block):
                    pub.publish(AudioChunk(sample_rate=RATE, channels=1, samples=audio[j:j + block].tolist()))
                    if end_of_speech is None and j + block >= len(speech):
                        end_of_speech = start + len(speech) / RATE
                    wait = start + (j + block) / RATE - time.monotonic()
                    end = time.monotonic() + max(0.0, wait)
                    while time.monotonic() < end:
                        rclpy.spin_once(node, timeout_sec=max(0.0, end - time.monotonic()))
                if len(arrivals) > before:
                    latencies.append((arrivals[before][0] - end_of_speech) * 1000)
                    heard.append(arrivals[before][1])
            node.destroy_node()
    finally:
        node_proc.terminate()
        node_proc.wait(timeout=20)
    lat = np.array(latencies)
    print(f"speech to text, end of speech -> interjection published: p50 {np.percentile(lat, 50):.0f} ms, "
          f"p95 {np.percentile(lat, 95):.0f} ms ({len(lat)}/{args.n} phrases recognized; includes the VAD's 500 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
