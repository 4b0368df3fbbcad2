"""Low-level chunk latency on this CPU: p50/p95 with torch at 1 and 2 threads, per domain camera
count, for the shipped architecture (random weights: latency does not depend on them). Also
parameters and peak memory (max RSS of this process).

  source scripts/env.bash && python bench/bench_low_latency.py
"""

from __future__ import annotations

import resource
import time

import numpy as np
import torch

from hirobot_low.configuration_flow_vla import FlowVLAConfig
from hirobot_low.data import image_tensor
from hirobot_low.modeling_flow_vla import FlowVLA

SETUPS = {"table_bussing (2 cameras, 7-D)": (("shoulder", "wrist"), 7, 7),
          "sandwich (3 cameras, 14-D)": (("base", "left_wrist", "right_wrist"), 14, 14),
          "grocery (3 cameras, 16-D)": (("base", "left_wrist", "right_wrist"), 17, 16)}


def main(runs: int = 50) -> None:
    print(f"{'setup':<32} {'threads':>7} {'p50 ms':>7} {'p95 ms':>7} {'params':>8}")
    for name, (cams, sdim, adim) in SETUPS.items():
        cfg = FlowVLAConfig(cameras=cams, state_dim=sdim, action_dim=adim)
        model = FlowVLA(cfg).eval()
        raw = {c: np.random.default_rng(0).integers(0, 255, (224, 224, 3), dtype=np.uint8) for c in cams}
        for threads in (1, 2):
            torch.set_num_threads(threads)
            times = []
            for i in range(runs + 5):
                t0 = time.perf_counter()
                batch = {"images": image_tensor(raw, cams, cfg.image_size), "text": torch.randn(1, 384),
                         "state": torch.zeros(1, sdim)}
                model.predict_action_chunk(batch)
                if i >= 5:
                    times.append((time.perf_counter() - t0) * 1000)
            print(f"{name:<32} {threads:>7} {np.percentile(times, 50):>7.1f} {np.percentile(times, 95):>7.1f} "
                  f"{sum(p.numel() for p in model.parameters()) / 1e6:>7.2f}M")
    print(f"peak memory (max RSS): {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
