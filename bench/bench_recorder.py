"""Recorder throughput and loss: messages/s and MB/s written, with 224x224 images.

  bash scripts/test ... not needed: source scripts/env.bash && python bench/bench_recorder.py

Two runs, each a real recorder process and a real publisher process over DDS:
  rates  the graph's full rates (3 cameras at 10 Hz, joint states 50 Hz, chunks 10 Hz, commands 1 Hz)
  max    one camera published as fast as the publisher can (reliable QoS)
Prints, per run, what was sent, what the bag holds, the loss, and the recorder's throughput.
"""

from __future__ import annotations

import json
import pathlib
import shutil
import signal
import subprocess
import sys
import tempfile
import time

from hirobot_common import topics
from hirobot_common.bag import BagReader

HERE = pathlib.Path(__file__).resolve().parent
HIROBOT = shutil.which("hirobot")


def run(mode: str, seconds: float, work: pathlib.Path, compression: str = "none") -> dict:
    bag = work / f"bench_{mode}_{compression}"
    wanted = [topics.camera("base")] if mode == "max" else [
        topics.camera(c) for c in ("base", "left_wrist", "right_wrist")] + [
        topics.JOINT_STATES, topics.ACTION_CHUNK, topics.COMMAND]
    rec = subprocess.Popen([HIROBOT, "bag", "record", "-o", str(bag), "--compression", compression, *wanted],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    time.sleep(1.5)
    load = subprocess.run([sys.executable, str(HERE / "graph_load.py"), "--seconds", str(seconds),
                           *(["--max-images"] if mode == "max" else [])], capture_output=True, text=True, check=True)
    sent = json.loads(load.stdout.strip().splitlines()[-1])
    time.sleep(1.0)
    rec.send_signal(signal.SIGINT)
    rec.wait(30)
    reader = BagReader(bag)
    got = {name: info.count for name, info in reader.topics().items()}
    start, end = reader.time_range()
    size = sum(f.stat().st_size for f in reader.files)
    total_sent, total_got = sum(sent["sent"].values()), sum(got.values())
    span = max((end - start) / 1e9, 1e-9)
    return {"mode": mode, "compression": compression, "seconds": round(sent["seconds"], 2),
            "sent": total_sent, "recorded": total_got, "lost": total_sent - total_got,
            "per_topic_lost": {t: n - got.get(t, 0) for t, n in sent["sent"].items() if n != got.get(t, 0)},
            "msgs_per_s": round(total_got / span, 1), "MB_per_s_written": round(size / span / 1e6, 2),
            "bag_MB": round(size / 1e6, 1)}


def main() -> None:
    work = pathlib.Path(tempfile.mkdtemp(prefix="hirobot-bench-"))
    try:
        results = [run("rates", 10.0, work), run("rates", 10.0, work, "zstd"), run("max", 5.0, work)]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"{'mode':<6} {'compr':<5} {'sent':>6} {'recorded':>8} {'lost':>5} {'msgs/s':>8} {'MB/s':>7} {'bag MB':>7}")
    for r in results:
        print(f"{r['mode']:<6} {r['compression']:<5} {r['sent']:>6} {r['recorded']:>8} {r['lost']:>5} "
              f"{r['msgs_per_s']:>8} {r['MB_per_s_written']:>7} {r['bag_MB']:>7}  {r['per_topic_lost'] or ''}")


if __name__ == "__main__":
    main()
