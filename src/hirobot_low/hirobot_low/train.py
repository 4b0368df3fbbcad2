"""Train the low-level policy on demonstration episodes. Resumable, DDP-ready.

  python -m hirobot_low.train --domain table_bussing --demos demos --out checkpoints/low_table_bussing
  python -m hirobot_low.train ... --demos demos demos_recovery --init checkpoints/low_table_bussing   (DAgger round)
  torchrun --nproc-per-node 2 -m hirobot_low.train ...        (gloo on CPU, nccl on GPUs)
  python -m hirobot_high.train_flat ...   (the flat VLA with synthetic data: this trainer, p_gen words)

Recipe (the paper's): AdamW betas (0.9, 0.95), no weight decay, gradient clipping at 1, EMA 0.999, LR
warm-up then constant; state/action normalization stored in the checkpoint. Writes
<out>/train_log.csv, <out>/loss.png, the EMA checkpoint (config.json, model.safetensors) and
<out>/train_state.pt (to resume: run the same command again).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np
import torch

from hirobot_common.checkpoint import warm_start
from hirobot_common.training import distributed_setup, train

from hirobot_sim.scene import DOMAINS, FIXED_CAMERAS, arm_joint_dims, fixed_camera, sample_layout

from .checkpoint import save_checkpoint
from .configuration_flow_vla import FlowVLAConfig
from .data import GROUNDING_SEED, ChunkSamples, Mixed, PosedGroundingSamples
from .modeling_flow_vla import FlowVLA

# the table's shoulder camera looks past the arm, which hides objects; the low level uses the front one
LOW_LEVEL_CAMERAS = {"table_bussing": ("front", "wrist")}


def default_cameras(domain: str) -> tuple:
    return LOW_LEVEL_CAMERAS.get(domain, tuple(sample_layout(domain, 0).cameras))


def init_from(model, cfg: FlowVLAConfig, path, domain: str) -> list[str]:
    """``--init``. From this domain's policy (a DAgger round, a longer run): all its weights. From another
    domain's (pretraining on another embodiment, as pi0 starts from its cross-robot mixture): all but
    the normalization and action mask, which belong to its data, with each camera's embedding taken
    from the camera of the same name, else of the same kind (fixed / on an arm). Returns the weights
    that keep this model's own values."""
    init = json.loads((pathlib.Path(path) / "config.json").read_text())
    source_domain = init.get("meta", {}).get("domain", domain)
    if source_domain == domain:
        return warm_start(model, path)
    source = list(init["config"]["cameras"])

    def kind(d, camera):
        return "fixed" if fixed_camera(d, camera) else "arm"

    def adapt(state):
        for name in ("state_mean", "state_std", "action_mean", "action_std", "action_mask"):
            state.pop(name, None)
        old = state.pop("image_encoder.camera_embedding")
        rows = []
        for camera in cfg.cameras:
            j = source.index(camera) if camera in source else next(
                (i for i, c in enumerate(source) if kind(source_domain, c) == kind(domain, camera)), None)
            rows.append(old[j] if j is not None else torch.zeros_like(old[0]))
        state["image_encoder.camera_embedding"] = torch.stack(rows)
        return state

    return warm_start(model, path, adapt=adapt)


def embed_labels(labels) -> dict:
    from .text_encoder import shared_encoder

    labels = sorted(set(labels))
    vectors = shared_encoder()(labels)
    return {lab: vectors[i] for i, lab in enumerate(labels)}


def main(argv=None, words=None, words_share: float = 0.0) -> int:
    """``words``, ``words_share``: see ChunkSamples (a flat VLA's user words in place of commands)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--domain", required=True, choices=DOMAINS)
    ap.add_argument("--demos", required=True, nargs="+",
                    help="folder(s) of episode bags (hirobot demos generate; hirobot_low.recovery)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--batch-size", type=int, default=64, help="per process")
    ap.add_argument("--episodes", type=int, default=0, help="use only the first N episodes (0: all)")
    ap.add_argument("--config", default="{}", help="JSON overrides of FlowVLAConfig fields")
    ap.add_argument("--log-every", type=int, default=50)
    ap.add_argument("--save-every", type=int, default=1000)
    ap.add_argument("--init", help="start from this checkpoint's weights (layers it lacks keep their init)")
    ap.add_argument("--posed-grounding", type=int, default=0, metavar="N",
                    help="also N grounding-only samples: training layouts with the arms posed as in other demo "
                         "moments (data.PosedGroundingSamples); 0: none")
    ap.add_argument("--posed-share", type=float, default=0.25, help="their share of the samples drawn")
    ap.add_argument("--posed-layouts", type=int, default=0, metavar="N",
                    help="the grounding-only samples on N new layouts (seeds from data.GROUNDING_SEED: never a "
                         "demo's or a held-out one), half of them with the arms at the ready pose, where the "
                         "runner starts every pick; 0: on the demos' own layouts")
    ap.add_argument("--skip-outliers", action="store_true",
                    help="draw no sample from a demo whose actions lie over 50 standard deviations from the mean "
                         "(named in a warning either way; the normalization stays the one it was judged by)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads per process (0: torch default)")
    args = ap.parse_args(argv)

    world, rank, device = distributed_setup()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed + rank)
    out = pathlib.Path(args.out)

    from hirobot_sim.episodes import DemoDataset

    sets = [DemoDataset(d, domain=args.domain) for d in args.demos]
    episodes = [(ds, i) for ds in sets for i in range(len(ds))]
    n = min(len(episodes), args.episodes) if args.episodes else len(episodes)
    if n == 0:
        print(f"no successful {args.domain} episodes in {', '.join(args.demos)}", file=sys.stderr)
        return 2
    first = episodes[0][0].episode(episodes[0][1])
    overrides = json.loads(args.config)
    layout = sample_layout(args.domain, 0)
    cameras = overrides.pop("cameras", default_cameras(args.domain))
    fixed = [c.name for c in FIXED_CAMERAS[args.domain] if c.name in cameras]
    defaults = {"cameras": cameras, "keypoint_camera": fixed[0] if fixed else "",
                "wrist_keypoint_cameras": [c for c in cameras if c not in fixed],
                "state_dim": first.state.shape[1], "action_dim": first.action.shape[1],
                "relative_action_dims": [d for a in range(len(layout.arms)) for d in arm_joint_dims(a)]}
    cfg = FlowVLAConfig(**{**defaults, **overrides})
    del first
    words_share = words_share if words else 0.0
    data = ChunkSamples((ds.episode(i) for ds, i in episodes[:n]), cfg, embed_labels,  # one full episode in memory at a time
                        words=words, words_share=words_share, seed=args.seed + rank)
    skills = sorted({lab for labels in data.labels for lab in labels})
    # the pose the demos start from (recovery episodes start elsewhere; the median is the demos'): the
    # runner starts picks there (policy.READY_COMMANDS)
    ready_state = [round(float(x), 5) + 0.0 for x in np.median([s[0] for s in data.states], axis=0)]
    model = FlowVLA(cfg)
    model.set_normalization(**data.statistics())
    if args.init and not (out / "train_state.pt").is_file():
        new = init_from(model, cfg, args.init, args.domain)
        print(f"initialized from {args.init}; new: {new or 'nothing'}", file=sys.stderr)
    # under the normalization trained with, the init's where it has one (every rank finds the same)
    outliers = data.outliers(model.action_mean.numpy(), model.action_std.numpy())
    left_out = outliers if args.skip_outliers else []
    if rank == 0:
        for seed, z in outliers:
            print(f"warning: the {args.domain} episode of seed {seed} has actions {z} standard deviations from the "
                  "mean: a broken demo? (its samples would dominate the loss of every batch they are in)"
                  + ("; left out" if left_out else "; --skip-outliers leaves it out"), file=sys.stderr)
    data.leave_out(seed for seed, _ in left_out)
    if args.posed_grounding:
        layouts = range(GROUNDING_SEED, GROUNDING_SEED + args.posed_layouts) if args.posed_layouts else sorted(set(data.seeds))
        posed = PosedGroundingSamples(args.domain, layouts, np.concatenate(data.states), cfg, embed_labels,
                                      args.posed_grounding, seed=args.seed + rank,
                                      ready_state=np.array(ready_state, np.float32) if args.posed_layouts else None)
        data = Mixed(data, posed, args.posed_share)
    if rank == 0:
        params = sum(p.numel() for p in model.parameters())
        left = f" ({len(left_out)} left out)" if left_out else ""
        print(f"{args.domain}: {n} episodes{left}, {len(data)} samples, {params / 1e6:.2f} M parameters, "
              f"{world} process(es)", file=sys.stderr)

    def save(ema, step):
        save_checkpoint(ema, out, meta={"domain": args.domain, "step": step, "episodes": n, "skills": skills,
                                         "ready_state": ready_state,
                                         "synthetic_words_share": words_share})

    train(model, data, cfg, out, save, steps=args.steps, batch_size=args.batch_size, seed=args.seed,
          log_every=args.log_every, save_every=args.save_every, title="flow-matching loss",
          world=world, rank=rank, device=device)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
