"""Train the high-level VLM on p_gen conversations at demo frames. Resumable, DDP-ready.

  python -m hirobot_high.train --demos demos --out checkpoints/high
  python -m hirobot_high.train --demos demos --out checkpoints/high_no_synthetic --no-synthetic   (ablation)
  torchrun --nproc-per-node 2 -m hirobot_high.train ...

One model for the three domains. Same recipe as the low level (hirobot_common.training): AdamW
(0.9, 0.95), no weight decay, clip 1, EMA 0.999, warm-up then constant. The checkpoint stores the
sub-vocabulary and each domain's skill vocabulary (what the command decoder may emit).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import torch

from hirobot_common.checkpoint import save_checkpoint, warm_start
from hirobot_common.training import distributed_setup, train
from hirobot_sim.scene import DOMAINS

from .configuration_hi_vlm import DEMO_ORDER_ROWS, PLAIN_TASK, HiVLMConfig
from .data import (Conversations, build_vocab, collate, demo_conversations, domain_skills, encoder, oversample,
                   precompute_text_features, scene_labels)
from .modeling_hi_vlm import HiVLM
from .pgen import CLARIFY, Generator
from .rollouts import load_rollouts
from .vision_pretrain import VISION_PARTS, load_vision


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", required=True, help="folder of episode bags (hirobot demos generate)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--domains", default=",".join(DOMAINS))
    ap.add_argument("--episodes", type=int, default=0, help="at most N episodes per domain (0: all)")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--batch-size", type=int, default=32, help="per process")
    ap.add_argument("--no-synthetic", action="store_true", help="ablation: labelled segments only, no p_gen")
    ap.add_argument("--config", default="{}", help="JSON overrides of HiVLMConfig fields")
    ap.add_argument("--log-every", type=int, default=50)
    ap.add_argument("--save-every", type=int, default=500)
    ap.add_argument("--vision", help="image encoder and grounding head pretrained by hirobot_high.vision_pretrain: "
                                     "loaded and kept frozen")
    ap.add_argument("--grounding", action="store_true",
                    help="train the grounding head with the VLM on the demos' skill histories (HiVLMConfig.scene_labels)")
    ap.add_argument("--init", help="start from this checkpoint's weights (layers it lacks keep their init; "
                                   "with --vision, all but the image encoder and head)")
    ap.add_argument("--affordance-domains", help="domains whose commands the grounding head may constrain at run "
                                                "time (comma-separated; default: all): leave out one where the head "
                                                "sees held-out demo frames poorly (hirobot_high.evaluate's grounding)")
    ap.add_argument("--put-gate-domains", default="",
                    help="domains where a put is allowed only once the head no longer sees the picked object "
                         "lying there (policy.affordable_skills; comma-separated; default: none)")
    ap.add_argument("--demo-order-margin", type=float, default=0.0,
                    help="in the domains whose demos' object order is known (policy.DEMO_ORDER_ROWS), a new pick "
                         "goes to the object the demos take first among those the VLM scores within this many nats "
                         "of its own choice (0: off)")
    ap.add_argument("--home-margin", default="", metavar="DOMAIN=NATS,...",
                    help="in these domains a first home with picks afforded needs the VLM to score it this many nats "
                         "above the likeliest of them, else that pick (policy HighLevelRunner.home_margin; default: none)")
    ap.add_argument("--words-margin", default="", metavar="DOMAIN=NATS,...",
                    help="in these domains the demo-order choice also weighs the picks the user's words push down at "
                         "most this many nats more than the VLM's own (policy HighLevelRunner.words_margin; default: none)")
    ap.add_argument("--oversample", default="",
                    help="SCENARIO=K,...: each conversation of these scenario types K times (a weak scenario's weight)")
    ap.add_argument("--rollouts", nargs="*", default=[],
                    help="folders of the high level's own closed-loop decisions labelled by the oracle "
                         "(hirobot_high.rollouts, DAgger), trained on beside the demos' conversations")
    ap.add_argument("--rollout-repeat", type=int, default=1, help="each rollout decision this many times an epoch")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args(argv)

    def per_domain(flag: str, value: str) -> dict:
        try:
            return {d: float(m) for d, _, m in (item.partition("=") for item in value.split(",") if item)}
        except ValueError:
            ap.error(f"{flag} {value!r}: expected DOMAIN=NATS,...")

    home_margins = per_domain("--home-margin", args.home_margin)
    words_margins = per_domain("--words-margin", args.words_margin)
    if set(words_margins) - set(PLAIN_TASK):  # else the checkpoint would not load for that domain (policy)
        ap.error(f"--words-margin: no plain task is known for {', '.join(sorted(set(words_margins) - set(PLAIN_TASK)))} "
                 f"(configuration_hi_vlm.PLAIN_TASK: {', '.join(PLAIN_TASK)})")

    world, rank, device = distributed_setup()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed + rank)
    overrides = json.loads(args.config)
    domains = args.domains.split(",")
    vision = load_vision(args.vision) if args.vision else None
    grounding = list(vision.cfg.scene_labels) if vision else scene_labels(domains) if args.grounding else []
    if vision:
        overrides["freeze_vision"] = not args.grounding
        for field in ("image_size", "image_grid", "d_model"):  # what the pretrained encoder was made for
            overrides.setdefault(field, getattr(vision.cfg, field))
    size = overrides.get("image_size", HiVLMConfig.image_size)
    examples, frames, scenes, states, n_episodes = demo_conversations(
        args.demos, domains, size, Generator(seed=args.seed), synthetic=not args.no_synthetic,
        episodes_per_domain=args.episodes, seed=args.seed, labels=grounding if args.grounding else [])
    if not examples:
        print(f"no successful episodes of {domains} in {args.demos}", file=sys.stderr)
        return 2
    examples = oversample(examples, args.oversample)
    n_rollout = 0
    for folder in args.rollouts:
        extra, extra_frames, extra_states = load_rollouts(folder, size)
        if not extra:
            print(f"--rollouts {folder}: no collected episodes there", file=sys.stderr)
            return 2
        examples += extra * args.rollout_repeat
        frames.update(extra_frames)
        states.update(extra_states)
        n_rollout += len(extra)
    skills = {d: domain_skills(d) for d in domains}
    affordance_domains = args.affordance_domains.split(",") if args.affordance_domains else domains
    texts = [ex.command for ex in examples] + [ex.utterance for ex in examples] + [CLARIFY]
    texts += [s for labels in skills.values() for s in labels]
    vocab = build_vocab(texts)
    init_vocab = []
    if args.init:  # the warm start's answer vocabulary first (its output layer stays aligned), then new tokens
        init_vocab = json.loads((pathlib.Path(args.init) / "config.json").read_text())["config"]["vocab"]
        vocab = list(init_vocab) + sorted(set(vocab) - set(init_vocab))
    cfg = HiVLMConfig(vocab=vocab, scene_labels=grounding, **overrides)
    word_vectors = encoder().word.weight[torch.tensor(vocab)].detach()
    model = HiVLM(cfg, word_vectors)

    def grow_vocabulary(state: dict) -> dict:
        """New answer tokens start with output bias 0; word vectors come from MiniLM anyway."""
        grown = len(vocab) - len(init_vocab)
        state = {k: v for k, v in state.items() if k not in ("word_vectors", "vocab_ids")}
        if grown and "out_bias" in state:
            state["out_bias"] = torch.cat([state["out_bias"], state["out_bias"].new_zeros(grown)])
        return state

    if args.init and not (pathlib.Path(args.out) / "train_state.pt").is_file():
        if len(vocab) > len(init_vocab):
            print(f"--init {args.init}: {len(vocab) - len(init_vocab)} new answer token(s) "
                  f"({encoder().tokenizer.decode(vocab[len(init_vocab):][:12])!r})", file=sys.stderr)
        new = warm_start(model, args.init, skip=VISION_PARTS if vision else (), adapt=grow_vocabulary)
        print(f"initialized from {args.init}; new: {new or 'nothing'}", file=sys.stderr)
    if vision and not (pathlib.Path(args.out) / "train_state.pt").is_file():
        try:
            for part in VISION_PARTS:
                getattr(model, part).load_state_dict(getattr(vision, part).state_dict())
        except RuntimeError as exc:
            raise SystemExit(f"--vision {args.vision} does not fit this model's config "
                             f"(image_size, image_grid, d_model): {str(exc)[:300]}") from None
        print(f"image encoder and grounding head from {args.vision}"
              f"{' (trained on)' if args.grounding else ' (frozen)'}", file=sys.stderr)
    encoded = precompute_text_features(examples, cfg)
    data = Conversations(examples, frames, cfg, scenes, states)
    if rank == 0:
        params = sum(p.numel() for p in model.parameters())
        print(f"{n_episodes} episodes, {len(examples)} conversations ({n_rollout} closed-loop decisions x "
              f"{args.rollout_repeat}; {encoded} distinct texts), vocabulary {len(vocab)}, "
              f"{params / 1e6:.2f} M parameters, {world} process(es)", file=sys.stderr)

    def save(ema, step):
        save_checkpoint(ema, args.out, "hi_vlm", meta={"step": step, "episodes": n_episodes, "skills": skills,
                                                       "affordance_domains": affordance_domains,
                                                       "put_gate_domains": [d for d in args.put_gate_domains.split(",") if d],
                                                       "demo_order_margins": {d: args.demo_order_margin for d in domains
                                                                              if args.demo_order_margin and d in DEMO_ORDER_ROWS},
                                                       "home_margins": home_margins, "words_margins": words_margins,
                                                       "synthetic": not args.no_synthetic, "examples": len(examples),
                                                       "rollout_decisions": n_rollout})

    train(model, data, cfg, args.out, save, steps=args.steps, batch_size=args.batch_size, seed=args.seed,
          log_every=args.log_every, save_every=args.save_every, collate_fn=collate, title="next-token loss",
          world=world, rank=rank, device=device)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
