"""Times LeRobot's ACT policy (default config, random weights) on hirobot-shaped inputs.

Runs inside the separate LeRobot venv (bench/setup_lerobot_venv.sh): torchvision, which ACT needs,
does not import beside the project's torch. Prints one JSON line per (setup, threads).

  .venv-lerobot/bin/python bench/lerobot_act_timing.py --cameras 2 --state 7 --action 7
"""

import argparse
import json
import time

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cameras", type=int, required=True)
    ap.add_argument("--state", type=int, required=True)
    ap.add_argument("--action", type=int, required=True)
    ap.add_argument("--runs", type=int, default=30)
    args = ap.parse_args()
    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (args.state,))}
    for i in range(args.cameras):
        inputs[f"observation.images.cam{i}"] = PolicyFeature(FeatureType.VISUAL, (3, 224, 224))
    cfg = ACTConfig(input_features=inputs, output_features={"action": PolicyFeature(FeatureType.ACTION, (args.action,))},
                    pretrained_backbone_weights=None, chunk_size=50, n_action_steps=50, device="cpu")
    policy = ACTPolicy(cfg).eval()
    params = sum(p.numel() for p in policy.parameters())
    batch = {k: torch.rand(1, *f.shape) for k, f in inputs.items()}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        times = []
        with torch.no_grad():
            for i in range(args.runs + 3):
                t0 = time.perf_counter()
                chunk = policy.predict_action_chunk(batch)
                if i >= 3:
                    times.append((time.perf_counter() - t0) * 1000)
        print(json.dumps({"threads": threads, "p50_ms": float(np.percentile(times, 50)),
                          "p95_ms": float(np.percentile(times, 95)), "params": params,
                          "chunk_shape": list(chunk.shape)}), flush=True)


if __name__ == "__main__":
    main()
