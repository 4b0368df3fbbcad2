"""Train the low-level policy on demonstration episodes. Resumable, DDP-ready.

  python -m hirobot_low.train --domain table_bussing --demos demos --out checkpoints/low_table_bussing
  torchrun --nproc-per-node 2 -m hirobot_low.train ...        (gloo on CPU, nccl on GPUs)

Recipe (the paper's): AdamW betas (0.9, 0.95), no weight decay, gradient clipping at 1, EMA 0.999, LR
warm-up then constant; state/action normalization stored in the checkpoint. Writes
<out>/train_log.csv, <out>/loss.png, the EMA checkpoint (config.json, model.safetensors) and
<out>/train_state.pt (to resume: run the same command again).
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import os
import pathlib
import sys
import time

import numpy as np
import torch
import torch.distributed as dist

from .checkpoint import save_checkpoint
from .configuration_flow_vla import FlowVLAConfig
from .data import ChunkSamples
from .modeling_flow_vla import FlowVLA

DOMAIN_CAMERAS = {"table_bussing": ("shoulder", "wrist"), "sandwich": ("base", "left_wrist", "right_wrist"),
                  "grocery": ("base", "left_wrist", "right_wrist")}


def embed_labels(labels) -> dict:
    from .text_encoder import shared_encoder

    labels = sorted(set(labels))
    vectors = shared_encoder()(labels)
    return {lab: vectors[i] for i, lab in enumerate(labels)}


def plot_losses(rows: list, path: pathlib.Path) -> None:
    """A small PNG of the loss curve (log scale), drawn with OpenCV: no plotting library needed."""
    import cv2

    if len(rows) < 2:
        return
    w, h, m = 640, 360, 40
    steps = np.array([r["step"] for r in rows], float)
    loss = np.log10(np.maximum([r["loss"] for r in rows], 1e-6))
    img = np.full((h, w, 3), 255, np.uint8)
    xs = m + (steps - steps.min()) / max(np.ptp(steps), 1) * (w - 2 * m)
    ys = h - m - (loss - loss.min()) / max(np.ptp(loss), 1e-9) * (h - 2 * m)
    cv2.polylines(img, [np.stack([xs, ys], 1).astype(np.int32)], False, (200, 60, 20), 2, cv2.LINE_AA)
    cv2.rectangle(img, (m, m), (w - m, h - m), (0, 0, 0), 1)
    cv2.putText(img, f"flow-matching loss (log10) {10 ** loss.max():.3g} .. {10 ** loss.min():.3g}", (m, m - 12),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"step {int(steps.min())} .. {int(steps.max())}", (m, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--domain", required=True, choices=sorted(DOMAIN_CAMERAS))
    ap.add_argument("--demos", required=True, help="folder of episode bags (hirobot demos generate)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--batch-size", type=int, default=64, help="per process")
    ap.add_argument("--episodes", type=int, default=0, help="use only the first N episodes (0: all)")
    ap.add_argument("--config", default="{}", help="JSON overrides of FlowVLAConfig fields")
    ap.add_argument("--log-every", type=int, default=50)
    ap.add_argument("--save-every", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads per process (0: torch default)")
    args = ap.parse_args(argv)

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1:
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed + rank)
    out = pathlib.Path(args.out)

    from hirobot_sim.episodes import DemoDataset
    from hirobot_sim.scene import ARM_JOINTS, sample_layout

    demos = DemoDataset(args.demos, domain=args.domain)
    n = min(len(demos), args.episodes) if args.episodes else len(demos)
    if n == 0:
        print(f"no successful {args.domain} episodes in {args.demos}", file=sys.stderr)
        return 2
    episodes = [demos.episode(i) for i in range(n)]
    overrides = json.loads(args.config)
    layout = sample_layout(args.domain, 0)
    cfg = FlowVLAConfig(cameras=DOMAIN_CAMERAS[args.domain], state_dim=episodes[0].state.shape[1],
                        action_dim=episodes[0].action.shape[1],
                        relative_action_dims=[a * (ARM_JOINTS + 1) + j for a in range(len(layout.arms)) for j in range(ARM_JOINTS)],
                        **overrides)
    data = ChunkSamples(episodes, cfg, embed_labels(lab for ep in episodes for lab in ep.labels))
    model = FlowVLA(cfg)
    model.set_normalization(**data.statistics())
    model.to(device)
    ema = copy.deepcopy(model).requires_grad_(False)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / cfg.warmup_steps))
    step, rows = 0, []
    state_file = out / "train_state.pt"
    if state_file.is_file():
        saved = torch.load(state_file, map_location=device, weights_only=False)
        model.load_state_dict(saved["model"])
        ema.load_state_dict(saved["ema"])
        opt.load_state_dict(saved["opt"])
        sched.load_state_dict(saved["sched"])
        step, rows = saved["step"], saved["log"]
        if rank == 0:
            print(f"resuming from step {step}", file=sys.stderr)
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    sampler = torch.utils.data.RandomSampler(data, replacement=True, num_samples=10**9,
                                             generator=torch.Generator().manual_seed(args.seed + 1000 * rank + step))
    loader = iter(torch.utils.data.DataLoader(data, batch_size=args.batch_size, sampler=sampler, num_workers=0))
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        params = sum(p.numel() for p in model.parameters())
        print(f"{args.domain}: {n} episodes, {len(data)} samples, {params / 1e6:.2f} M parameters, "
              f"{world} process(es)", file=sys.stderr)

    def save():
        if rank != 0:
            return
        torch.save({"model": model.state_dict(), "ema": ema.state_dict(), "opt": opt.state_dict(),
                    "sched": sched.state_dict(), "step": step, "log": rows}, state_file.with_suffix(".tmp"))
        os.replace(state_file.with_suffix(".tmp"), state_file)
        save_checkpoint(ema, out, meta={"domain": args.domain, "step": step, "episodes": n,
                                         "skills": sorted(data.text_table)})
        with open(out / "train_log.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=["step", "loss", "lr", "seconds"])
            writer.writeheader()
            writer.writerows(rows)
        plot_losses(rows, out / "loss.png")

    t0, window = time.monotonic(), []
    while step < args.steps:
        batch = {k: v.to(device) for k, v in next(loader).items()}
        loss, _ = net(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        sched.step()
        with torch.no_grad():
            for e, p in zip(ema.parameters(), model.parameters()):
                e.lerp_(p, 1.0 - cfg.ema_decay)
        step += 1
        window.append(loss.item())
        if step % args.log_every == 0 or step == args.steps:
            rows.append({"step": step, "loss": float(np.mean(window)), "lr": sched.get_last_lr()[0],
                         "seconds": round(time.monotonic() - t0, 1)})
            window = []
            if rank == 0:
                rate = step / max(time.monotonic() - t0, 1e-9)
                print(f"step {step}/{args.steps}  loss {rows[-1]['loss']:.4f}  lr {rows[-1]['lr']:.2e}  "
                      f"{rate:.1f} steps/s", file=sys.stderr, flush=True)
        if step % args.save_every == 0 or step == args.steps:
            save()
    if world > 1:
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
