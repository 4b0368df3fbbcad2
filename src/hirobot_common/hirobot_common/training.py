"""The training loop both policies share: the paper's recipe, resumable, DDP-ready, logged.

AdamW (betas and no weight decay from the config), gradient clipping, an EMA of the weights (what gets
saved and served; its decay warms up as (1 + step) / (10 + step) to the config's: with a flat 0.999 the
initial weights, a warm start's or a fresh random init, would still be 37% of it after 1000 steps), linear LR warm-up then constant. ``torchrun`` / ``torch.distributed.run`` sets
WORLD_SIZE/RANK: the loop then wraps the model in DistributedDataParallel (gloo on CPU, nccl on GPUs)
and each rank draws its own samples. Rank 0 writes <out>/train_state.pt (resume: run the same command
again), <out>/train_log.csv, <out>/loss.png and the EMA checkpoint through ``save_fn(ema, step)``.
"""

from __future__ import annotations

import copy
import csv
import os
import pathlib
import sys
import time

import numpy as np


def distributed_setup():
    """(world size, rank, device); initializes the process group under torchrun."""
    import torch
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu")
    return world, rank, device


def plot_losses(rows: list, path: pathlib.Path, title: str = "loss") -> None:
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
    cv2.putText(img, f"{title} (log10) {10 ** loss.max():.3g} .. {10 ** loss.min():.3g}", (m, m - 12),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"step {int(steps.min())} .. {int(steps.max())}", (m, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)


def train(model, data, cfg, out, save_fn, *, steps: int, batch_size: int, seed: int = 0, log_every: int = 50,
          save_every: int = 1000, collate_fn=None, title: str = "loss", world: int = 1, rank: int = 0,
          device=None) -> int:
    """Run (or resume) training; ``model(batch) -> (loss, info)``; returns the final step. Under
    torchrun the process group (from ``distributed_setup``) is torn down at the end."""
    import torch

    device = device or torch.device("cpu")
    out = pathlib.Path(out)
    model.to(device)
    ema = copy.deepcopy(model).requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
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
                                             generator=torch.Generator().manual_seed(seed + 1000 * rank + step))
    loader = iter(torch.utils.data.DataLoader(data, batch_size=batch_size, sampler=sampler, num_workers=0,
                                              collate_fn=collate_fn))
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)

    def save():
        if rank != 0:
            return
        torch.save({"model": model.state_dict(), "ema": ema.state_dict(), "opt": opt.state_dict(),
                    "sched": sched.state_dict(), "step": step, "log": rows}, state_file.with_suffix(".tmp"))
        os.replace(state_file.with_suffix(".tmp"), state_file)
        save_fn(ema, step)
        with open(out / "train_log.csv", "w", newline="") as f:
            extra = sorted({k for r in rows for k in r} - {"step", "loss", "lr", "seconds"})
            writer = csv.DictWriter(f, fieldnames=["step", "loss", "lr", "seconds", *extra])
            writer.writeheader()
            writer.writerows(rows)
        plot_losses(rows, out / "loss.png", title)

    t0, window, parts, start = time.monotonic(), [], {}, step
    while step < steps:
        batch = {k: v.to(device) if hasattr(v, "to") else v for k, v in next(loader).items()}
        loss, info = net(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        sched.step()
        with torch.no_grad():  # decay warmed up: the EMA of a short run is not mostly its initial weights
            decay = min(cfg.ema_decay, (1 + step) / (10 + step))
            for e, p in zip(ema.parameters(), model.parameters()):
                e.lerp_(p, 1.0 - decay)
            for e, b in zip(ema.buffers(), model.buffers()):  # batch norm's statistics: the model's own
                e.copy_(b)
        step += 1
        window.append(loss.item())
        for k, v in info.items():  # the loss's parts (auxiliary losses), logged beside it
            if k != "loss":
                parts.setdefault(k, []).append(v)
        if step % log_every == 0 or step == steps:
            rows.append({"step": step, "loss": float(np.mean(window)), "lr": sched.get_last_lr()[0],
                         "seconds": round(time.monotonic() - t0, 1), **{k: float(np.mean(v)) for k, v in parts.items()}})
            window, parts = [], {}
            if rank == 0:
                rate = (step - start) / max(time.monotonic() - t0, 1e-9)
                eta = (steps - step) / max(rate, 1e-9)
                shown = "".join(f"  {k} {v:.4f}" for k, v in rows[-1].items() if k not in ("step", "loss", "lr", "seconds"))
                print(f"step {step}/{steps}  loss {rows[-1]['loss']:.4f}{shown}  lr {rows[-1]['lr']:.2e}  "
                      f"{rate:.1f} steps/s  eta {eta / 60:.0f} min", file=sys.stderr, flush=True)
        if step % save_every == 0 or step == steps:
            save()
    if world > 1:
        import torch.distributed as dist
        dist.destroy_process_group()
    return step
