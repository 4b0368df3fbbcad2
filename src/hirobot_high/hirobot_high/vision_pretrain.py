"""Pretrain the high level's image encoder on what is still to be picked, from simulated scenes.

Trained on next-token loss alone over ~500 demo layouts, the VLM named objects that were not on the
table (all 16 table-bussing pick failures kept in its held-out evaluation report). The simulator knows the truth of
every scene it renders, so the encoder first learns to see: for each pick command of the three domains,
is that object still to be picked in this image. Thousands of random layouts (seeds from
``FIRST_SEED``, far from the demos' and the held-out ones), each seen several times with a random share
of its objects already put away where the task puts them (the bin, the box, the sandwich stack, the
basket), the arms in random poses over the table (occlusion), some holding an object (taken, not still
to pick), the grocery base at the start, the shelf or the checkout table. The head reads the very image tokens the VLM's prefix gets, so what it learns
is there for the VLM; ``hirobot_high.train --vision`` then trains the VLM on top of the frozen encoder,
and decoding keeps to what the head sees (``affordances``, policy.py).

  python -m hirobot_high.vision_pretrain render --out scenes --layouts 5000,2500,2500 --workers 2
  python -m hirobot_high.vision_pretrain train --scenes scenes --out checkpoints/high_vision   # 3000 steps of 64
  python -m hirobot_high.vision_pretrain train --scenes scenes --out NEW --init OLD --head-only   # the head alone
  python -m hirobot_high.vision_pretrain install-head --vision NEW --vlm checkpoints/high --out OUT
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time
import zipfile

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hirobot_sim.scene import DOMAINS

from .configuration_hi_vlm import OVERVIEW_CAMERA, HiVLMConfig
from .modeling_hi_vlm import ImageEncoder, SceneHead, random_shift

FIRST_SEED = 100_000      # layouts of the pretraining scenes: never a demo's (0...) or a held-out one's (1000...)
SHARD_LAYOUTS = 50        # layouts per file: the unit of resuming
HELD_OUT_SHARDS = 1       # per domain, the last shard is kept out of training (its AUC is reported)
OTHER_DOMAIN_WEIGHT = 0.05
HELD_SHARE = 0.3          # per arm, the share of views just after a grasp, made or missed
# a small conv net learns fast here: a higher rate, and an EMA that keeps up (0.999 trailed by ~1000
# steps, held-out AUC 0.58 where the raw weights had 0.97)
PRETRAIN_DEFAULTS = {"lr": 1e-3, "ema_decay": 0.99}
VISION_PARTS = ("image_encoder", "scene_head")   # what the VLM takes from a pretrained ScenePretrainer


# --- scenes ------------------------------------------------------------------------------------------
def start_state(world) -> tuple:
    return world.data.qpos.copy(), world.data.ctrl.copy(), dict(world.attached)


def put_in_basket(world, objects) -> None:
    """Pose ``objects`` in the grocery basket's slots, riding on it: taken from the shelf."""
    from hirobot_sim.expert import BASKET_SLOTS

    R = world.data.xmat[world.body["basket"]].reshape(3, 3)
    for i, o in enumerate(objects):
        slot = BASKET_SLOTS[i % len(BASKET_SLOTS)]
        pos = world.position("basket") + R @ np.array([slot[0], slot[1], 0.0])
        world.set_object_position(o, pos + [0.0, 0.0, world.layout.object(o).kind_info.half_height + 0.005], ride_on="basket")


def random_view(world, rng: np.random.Generator, start: tuple) -> set[str]:
    """Pose ``world`` (whose ``start_state`` is ``start``) as a random moment of its task; returns the
    ids of the objects still to be picked."""
    from hirobot_sim.expert import SHELF_STOP, TABLE_STOP, IKError, home_configuration, place_target, solve_ik

    from .intent import natural_destination

    qpos, ctrl, attached = start
    world.data.qpos[:] = qpos
    world.data.ctrl[:] = ctrl  # else the arms drive to the last view's pose while objects settle
    world.data.qvel[:] = 0.0
    world.attached = dict(attached)
    world.held = [None] * len(world.arms)
    lay = world.layout
    objects = [o.id for o in lay.objects]
    done_share = rng.uniform(0.0, 1.0)
    done = [o for o in objects if rng.random() < done_share]
    if lay.domain == "sandwich":  # the stack starts with bread
        done.sort(key=lambda o: lay.object(o).kind != "bread")
    if lay.mobile:  # the task's moments: nothing taken yet at the start, all of it at the checkout
        where = rng.integers(3)
        stop = [(0.0, 0.0, 0.0), SHELF_STOP, TABLE_STOP][where]
        done = [[], done, objects][where]
        world.set_base_pose(stop[0] + rng.normal(0, 0.03), stop[1] + rng.normal(0, 0.03), stop[2] + rng.normal(0, 0.05))
        put_in_basket(world, done)
    else:
        stack: list = []
        height: dict = {}  # dropped into a box one above the other: overlapping bodies would fly apart
        for o in done:
            dest, half = natural_destination(lay, o), lay.object(o).kind_info.half_height
            pos, _ = place_target(world, o, dest, stack)
            lift = 0.0 if dest == "cutting_board" else height.get(dest, 0.0) + half
            world.set_object_position(o, pos + [rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), lift + 0.005])
            height[dest] = height.get(dest, 0.0) + 2 * half
            stack.append(o)
        world.settle(0.4)
    remaining = [o for o in objects if o not in done]
    for arm in range(len(world.arms)):
        q = home_configuration(world, arm)
        if rng.random() < 0.7:  # reaching over the table, maybe toward an object
            target = world.position(rng.choice(remaining)).copy() if remaining and rng.random() < 0.6 else \
                world.grip_position(arm) + rng.uniform([-0.15, -0.2, -0.15], [0.15, 0.2, 0.05])
            target = target + [0.0, 0.0, rng.uniform(0.03, 0.2)]
            try:
                q = solve_ik(world, arm, target, iters=60)
            except IKError:
                pass
        world.set_arm_configuration(arm, q + rng.normal(0, 0.05, q.shape))
    # the moment after a grasp: the put gate asks the head whether the picked object still lies there,
    # and one held low over the table looked it. Half of these views hold it (taken, lifted 0-15 cm),
    # half have the fingers closed a few cm beside it (a missed grasp: still to pick)
    for arm in range(len(world.arms)):
        if remaining and rng.random() < HELD_SHARE:
            o = remaining[int(rng.integers(len(remaining)))]
            taken = rng.random() < 0.5
            offset = [0.0, 0.0, rng.uniform(0.0, 0.15)] if taken else \
                [*rng.choice([-1, 1], 2) * rng.uniform(0.03, 0.1, 2), rng.uniform(0.0, 0.05)]
            try:
                world.set_arm_configuration(arm, solve_ik(world, arm, world.position(o) + offset, iters=60))
            except IKError:
                continue
            if taken:
                world.hold(arm, o)
                remaining.remove(o)
            else:
                world.close_gripper(arm)
    return set(remaining)


def render_shard(domain: str, first_seed: int, layouts: int, views: int, size: int, labels: list[str]) -> dict:
    """{images (N, 3, size, size) uint8, target (N, K) float32 (1: still to pick), weight (N, K)}."""
    import cv2

    from hirobot_sim.expert import pick_label
    from hirobot_sim.world import World

    from .data import domain_pick_labels

    index = {label: i for i, label in enumerate(labels)}
    weight = np.zeros(len(labels), np.float32)
    weight[[index[s] for s in domain_pick_labels(domain) if s in index]] = 1.0
    rng = np.random.default_rng([first_seed, DOMAINS.index(domain)])
    images, targets = [], []
    for seed in range(first_seed, first_seed + layouts):
        try:
            world = World(domain, seed)
        except RuntimeError:  # a layout that cannot be placed without overlap: there are plenty more
            continue
        start = start_state(world)
        for _ in range(views):
            remaining = random_view(world, rng, start)
            image = world.render(OVERVIEW_CAMERA[domain])
            images.append(cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA).transpose(2, 0, 1))
            t = np.zeros(len(labels), np.float32)
            for o in remaining:
                t[index[pick_label(world.layout, o)]] = 1.0
            targets.append(t)
        world.close()
    return {"images": np.stack(images), "target": np.stack(targets), "weight": np.tile(weight, (len(targets), 1))}


def _shard_job(job) -> str:
    render_fn, args, path = job
    tmp = path.with_suffix(".tmp.npz")  # renamed when whole: a shard cut off mid-write is rendered again
    np.savez(tmp, **render_fn(*args))
    tmp.rename(path)
    return path.name


def render_shards(jobs: list, out, workers: int) -> None:
    """Run ``jobs`` ((render_fn, args, path): ``render_fn(*args)`` -> the shard's arrays, written to
    ``path``) in ``workers`` processes, with progress."""
    import multiprocessing as mp

    print(f"{len(jobs)} shards to render into {out}", file=sys.stderr)
    t0 = time.monotonic()
    with mp.get_context("spawn").Pool(max(1, workers)) as pool:
        for i, name in enumerate(pool.imap_unordered(_shard_job, jobs), 1):
            rate = i / (time.monotonic() - t0)
            print(f"[{i}/{len(jobs)}] {name}  eta {(len(jobs) - i) / rate / 60:.1f} min", file=sys.stderr, flush=True)


def read_shard(path, render_command: str) -> dict:
    """A rendered shard's {images, target, weight}; one that cannot be read says how to render it again."""
    try:
        with np.load(path) as z:
            return {k: z[k] for k in ("images", "target", "weight")}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise SystemExit(f"{path} cannot be read ({exc}): delete it and run `{render_command}` again, which "
                         "renders only the missing shards") from None


def render(out, layouts: dict, views: int, size: int, workers: int) -> None:
    """Write ``out/{domain}_{first seed}.npz`` shards; those already there are kept (resumable)."""
    from .data import scene_labels

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    labels = scene_labels(DOMAINS)
    (out / "labels.json").write_text(json.dumps(labels, indent=1))
    jobs = []
    for d_i, domain in enumerate(DOMAINS):
        for k in range(math.ceil(layouts.get(domain, 0) / SHARD_LAYOUTS)):
            first = FIRST_SEED + 100_000 * d_i + k * SHARD_LAYOUTS
            path = out / f"{domain}_{first}.npz"
            if not path.is_file():
                jobs.append((render_shard, (domain, first, min(SHARD_LAYOUTS, layouts[domain] - k * SHARD_LAYOUTS),
                                            views, size, labels), path))
    render_shards(jobs, out, workers)


# --- pretraining -------------------------------------------------------------------------------------
class ScenePretrainer(nn.Module):
    """The VLM's image encoder and grounding head alone: (B, 3, S, S) -> (B, K) logits, BCE on the truth."""

    def __init__(self, cfg: HiVLMConfig):
        super().__init__()
        self.cfg = cfg
        self.image_encoder = ImageEncoder(cfg)
        self.scene_head = SceneHead(cfg)

    def logits(self, images: torch.Tensor) -> torch.Tensor:
        return self.scene_head(self.image_encoder(images))

    def forward(self, batch: dict):
        images = batch["images"].float() / 255.0
        if self.training and self.cfg.augment_shift:
            images = random_shift(images[:, None], self.cfg.augment_shift)[:, 0]
        w = batch["weight"]
        loss = F.binary_cross_entropy_with_logits(self.logits(images), batch["target"], weight=w, reduction="sum")
        loss = loss / w.sum().clamp_min(1)
        return loss, {"loss": float(loss.detach())}


def load_vision(path) -> ScenePretrainer:
    from hirobot_common.checkpoint import load_checkpoint

    return load_checkpoint(path, "hi_vision", HiVLMConfig, ScenePretrainer, "pretrained vision",
                           "python -m hirobot_high.vision_pretrain train")[0]


class Scenes(torch.utils.data.Dataset):
    def __init__(self, shards: list):
        self.images = np.concatenate([s["images"] for s in shards])
        self.target = np.concatenate([s["target"] for s in shards])
        self.weight = np.concatenate([s["weight"] for s in shards])

    def __len__(self):
        return len(self.images)

    def __getitem__(self, i):
        return {"images": torch.from_numpy(self.images[i]), "target": torch.from_numpy(self.target[i]),
                "weight": torch.from_numpy(self.weight[i])}


def load_shards(folder) -> tuple[list[str], dict, dict]:
    """(labels, {domain: training shards}, {domain: held-out shards}), in today's label order."""
    from .data import scene_labels

    folder = pathlib.Path(folder)
    if not (folder / "labels.json").is_file():
        raise SystemExit(f"{folder}: no rendered scenes (labels.json); run `vision_pretrain render --out {folder}`")
    rendered = json.loads((folder / "labels.json").read_text())
    labels = scene_labels(DOMAINS)
    missing = set(labels) - set(rendered)
    if missing:
        raise SystemExit(f"{folder} was rendered without labels {sorted(missing)}: render it again")
    columns = [rendered.index(label) for label in labels]
    train_s, held = {}, {}
    for domain in DOMAINS:
        paths = sorted(folder.glob(f"{domain}_*.npz"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
        shards = []
        for p in paths:
            shard = read_shard(p, f"vision_pretrain render --out {folder}")
            target, weight = shard["target"][:, columns], shard["weight"][:, columns]
            # other domains' objects are never there: cheap negatives, at a small weight, that keep
            # the head's every output meaningful for the VLM's scene token
            shards.append({"images": shard["images"], "target": target,
                           "weight": np.where(weight > 0, weight, OTHER_DOMAIN_WEIGHT).astype(np.float32)})
        train_s[domain], held[domain] = shards[:-HELD_OUT_SHARDS], shards[-HELD_OUT_SHARDS:]
    return labels, train_s, held


def auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Probability that a random positive outranks a random negative (ties half)."""
    pos, neg = scores[positive], scores[~positive]
    if not len(pos) or not len(neg):
        return float("nan")
    order = np.argsort(np.concatenate([pos, neg]), kind="stable")
    ranks = np.empty(len(order))
    ranks[order] = np.arange(1, len(order) + 1)
    return float((ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def detection_scores(p: np.ndarray, positive: np.ndarray) -> dict:
    """AUC, and accuracy and F1 of "positive" at p > 0.5: (N,) probabilities against (N,) bools."""
    said = p > 0.5
    tp, fp, fn = int((said & positive).sum()), int((said & ~positive).sum()), int((~said & positive).sum())
    return {"auc": round(auc(p, positive), 4), "accuracy": round(float((said == positive).mean()), 4),
            "f1": round(2 * tp / max(2 * tp + fp + fn, 1), 4)}


@torch.no_grad()
def evaluate_scenes(model, shard: dict, batch: int = 64) -> dict:
    """AUC, accuracy and F1 at 0.5 of "still to pick" over the domain's labels on held-out scenes, and
    the share of scenes with every label right."""
    model.eval()
    probs = torch.cat([model.logits(torch.from_numpy(shard["images"][i:i + batch]).float() / 255.0).sigmoid()
                       for i in range(0, len(shard["images"]), batch)]).numpy()
    mine = shard["weight"][0] == 1
    p, t = probs[:, mine].ravel(), shard["target"][:, mine].ravel() > 0.5
    return {**detection_scores(p, t),
            "exact_scenes": round(float(((probs[:, mine] > 0.5) == (shard["target"][:, mine] > 0.5)).all(1).mean()), 4),
            "n": int(len(probs))}


def install_head(vision, vlm, out) -> int:
    """Copy the VLM checkpoint ``vlm`` to ``out`` with the grounding head of the vision checkpoint
    ``vision`` (trained --head-only on the encoder the VLM has): the affordances and the scene token
    then read the new head, and the rest of the VLM stays as trained. Returns the tensors replaced."""
    import shutil

    from hirobot_common.checkpoint import save_checkpoint

    from .policy import load_high_level

    vision, vlm, out = pathlib.Path(vision), pathlib.Path(vlm), pathlib.Path(out)
    head = load_vision(vision).state_dict()
    model, meta = load_high_level(vlm)  # a clear error for a missing or broken checkpoint
    weights = model.state_dict()
    for name, tensor in head.items():
        if name not in weights or weights[name].shape != tensor.shape:
            raise SystemExit(f"{vlm} has no {name} of shape {tuple(tensor.shape)}: not a VLM made with this vision")
        if name.startswith("image_encoder.") and not torch.equal(weights[name], tensor):
            raise SystemExit(f"{vision}'s image encoder is not the one {vlm} was trained on ({name} differs): "
                             "a head only fits its own encoder; train the VLM on this vision instead")
    replaced = [name for name in head if name.startswith("scene_head.")]
    model.load_state_dict({**weights, **{name: head[name] for name in replaced}})
    out.mkdir(parents=True, exist_ok=True)
    if out.resolve() != vlm.resolve():  # its logs and reports go along
        for f in vlm.iterdir():
            if f.is_file() and f.name not in ("config.json", "model.safetensors"):
                shutil.copy(f, out / f.name)
    save_checkpoint(model, out, "hi_vlm", meta=meta)
    return len(replaced)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="render labelled scenes (resumable)")
    r.add_argument("--out", required=True)
    r.add_argument("--layouts", default="5000,2500,2500", help=f"layouts per domain ({','.join(DOMAINS)})")
    r.add_argument("--views", type=int, default=4, help="random moments per layout")
    r.add_argument("--image-size", type=int, default=HiVLMConfig.image_size)
    r.add_argument("--workers", type=int, default=2)
    t = sub.add_parser("train", help="train the encoder and head (resumable)")
    t.add_argument("--scenes", required=True)
    t.add_argument("--out", required=True)
    t.add_argument("--steps", type=int, default=3000)
    t.add_argument("--batch-size", type=int, default=64)
    t.add_argument("--config", default="{}", help="JSON overrides of HiVLMConfig fields")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=0)
    t.add_argument("--init", help="start from this pretrained vision checkpoint (its config; --config is ignored)")
    t.add_argument("--head-only", action="store_true",
                   help="train the grounding head alone on the --init encoder: a VLM trained on that encoder "
                        "keeps the image features it knows, and takes the new head with a warm start")
    h = sub.add_parser("install-head", help="put a --head-only trained grounding head into a trained VLM")
    h.add_argument("--vision", required=True)
    h.add_argument("--vlm", required=True)
    h.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    if args.cmd == "install-head":
        print(f"{install_head(args.vision, args.vlm, args.out)} head tensors from {args.vision} in {args.out}", file=sys.stderr)
        return 0
    if args.cmd == "render":
        counts = [int(n) for n in args.layouts.split(",")]
        if len(counts) != len(DOMAINS):
            ap.error(f"--layouts needs {len(DOMAINS)} numbers ({','.join(DOMAINS)})")
        render(args.out, dict(zip(DOMAINS, counts)), args.views, args.image_size, args.workers)
        return 0

    from hirobot_common.checkpoint import save_checkpoint
    from hirobot_common.training import train

    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    labels, train_shards, held = load_shards(args.scenes)
    if args.head_only and not args.init:
        ap.error("--head-only trains the head on a pretrained encoder: give it --init")
    if args.init:
        model = load_vision(args.init)
        cfg = model.cfg
        if list(cfg.scene_labels) != labels:
            raise SystemExit(f"--init {args.init} was trained on other scene labels than {args.scenes} holds")
        model.image_encoder.requires_grad_(not args.head_only)
    else:
        cfg = HiVLMConfig(scene_labels=labels, **{**PRETRAIN_DEFAULTS, **json.loads(args.config)})
        model = ScenePretrainer(cfg)
    data = Scenes([s for d in DOMAINS for s in train_shards[d]])
    print(f"{len(data)} training scenes, {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters",
          file=sys.stderr)

    def save(ema, step):
        scores = {d: evaluate_scenes(ema, held[d][0]) for d in DOMAINS if held[d]}
        print(f"step {step}: held-out scenes {json.dumps(scores)}", file=sys.stderr, flush=True)
        save_checkpoint(ema, args.out, "hi_vision", meta={"step": step, "scenes": len(data), "held_out": scores,
                                                         "init": args.init, "head_only": args.head_only})

    train(model, data, cfg, args.out, save, steps=args.steps, batch_size=args.batch_size, seed=args.seed,
          save_every=500, title="still-to-pick BCE")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
