"""The look: which items are on the grocery shelf, seen in the base camera when the base arrives there.

The VLM sees the overview camera downscaled to 160 px: from the shelf stop an item there is ~6 px wide
in it, item colours vary by layout (a juice is green in one, orange in the next), and its grounding
head tells an item there from one not at AUC 0.63. Picks of items not on the shelf were Hi Robot's
commonest wrong command in the grocery closed loop (667 of 2250 decisions after "not the ..."). So
when the base arrives the robot looks once at the shelf's part of the base camera at its full
resolution (``LookSpec.crop``; the wrist cameras, at home, show the items cut off at their lower edge):
a small net (``LookNet``, from scratch, on views rendered with the simulator's truth) says which
kinds are there, and the runner affords no pick of any other (HighLevelRunner ``look``). An item whose
put into the basket has been sent leaves the list only once a look confirms it gone from the shelf (the
base still at the stop, the gripper empty): a put that misses may drop it back on the shelf, to pick
again, and cutting every item put cost the closed loop 253 decisions.

  python -m hirobot_high.look render --out look_scenes --layouts 3000 --workers 2
  python -m hirobot_high.look train --scenes look_scenes --out checkpoints/look_grocery
  python -m hirobot_high.look tune --look checkpoints/look_grocery --first-seed 100 --layouts 30 --write
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .configuration_hi_vlm import OVERVIEW_CAMERA
from .vision_pretrain import Scenes, evaluate_scenes, put_in_basket, read_shard, render_shards, start_state


@dataclass(frozen=True)
class LookSpec:
    drive: str             # the drive at whose end the robot looks (its stop: hirobot_sim.expert.DRIVE_STOPS)
    crop: tuple            # (top, bottom, left, right) of the overview camera's 224 x 224 image: the shelf
    container: str         # where the task puts what it takes ("put the juice in the basket")


# the shelf's items lie in rows ~60-95 of the base camera at the stop; the margin keeps them in view
# across the arrival tolerance (5 cm, 0.1 rad)
LOOKS = {"grocery": LookSpec("go to the shelf", (40, 112, 8, 216), "basket")}
FIRST_SEED = 600_000       # rendered layouts: never a demo's (0...), a held-out one's (1000...) or vision_pretrain's
SHARD_LAYOUTS = 50         # layouts per file: the unit of resuming; the last shard is held out
# the views around the look: the base within the drive's arrival tolerance (pose_at: 5 cm, 0.1 rad),
# the arms near home, the fingers as the low level's drive leaves them (closed up to ~0.4)
BASE_NOISE_M, BASE_NOISE_RAD, ARM_NOISE_RAD, MAX_GRIP = 0.02, 0.04, 0.04, 0.5


@dataclass
class LookConfig:
    """labels: the picks whose items it looks for; crop: LookSpec.crop, the input (3, H, W) it was
    trained on; widths: channels of the conv blocks (3x3 conv, batch norm, ReLU, 2x2 max pool: a
    6 px item stays a peak); augment_shift: training-time random shift in pixels (the base's pose
    noise); the rest: the low level's optimizer recipe, with a faster EMA for a small conv net."""

    labels: tuple = ()
    crop: tuple = (0, 224, 0, 224)
    widths: tuple = (32, 64, 64, 128)
    augment_shift: int = 4
    lr: float = 2e-3
    warmup_steps: int = 100
    betas: tuple = (0.9, 0.95)
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    ema_decay: float = 0.99
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.labels, self.crop, self.widths, self.betas = (tuple(self.labels), tuple(int(v) for v in self.crop),
                                                           tuple(int(v) for v in self.widths), tuple(self.betas))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "LookConfig":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown config field(s) {sorted(unknown)}: checkpoint from a newer hirobot?")
        return cls(**d)


class LookNet(nn.Module):
    """(B, 3, H, W) in [0, 1] -> (B, K) logits: is an item of each of cfg.labels on the shelf. Each
    label's evidence map is max-pooled over the image: an item there anywhere."""

    def __init__(self, cfg: LookConfig):
        super().__init__()
        self.cfg = cfg
        blocks, width = [], 3
        for w in cfg.widths:
            blocks += [nn.Conv2d(width, w, 3, padding=1), nn.BatchNorm2d(w), nn.ReLU(), nn.MaxPool2d(2)]
            width = w
        self.features = nn.Sequential(*blocks, nn.Conv2d(width, len(cfg.labels), 1))

    def logits(self, images: torch.Tensor) -> torch.Tensor:
        return self.features(images * 2.0 - 1.0).amax(dim=(2, 3))

    def forward(self, batch: dict):
        from hirobot_low.modeling_flow_vla import random_shift

        images = batch["images"].float() / 255.0
        if self.training and self.cfg.augment_shift:
            images = random_shift(images[:, None], self.cfg.augment_shift)[:, 0]
        loss = F.binary_cross_entropy_with_logits(self.logits(images), batch["target"])
        return loss, {"loss": float(loss.detach())}


def look_image(image, spec: LookSpec) -> np.ndarray:
    """(224, 224, 3) uint8 overview camera (other sizes are resized) -> (3, H, W) uint8: the look's crop."""
    image = np.asarray(image, np.uint8)
    if image.shape[:2] != (224, 224):
        import cv2
        image = cv2.resize(image, (224, 224), interpolation=cv2.INTER_AREA)
    top, bottom, left, right = spec.crop
    return image[top:bottom, left:right].transpose(2, 0, 1).copy()


# --- rendered views ----------------------------------------------------------------------------------
def look_view(world, rng: np.random.Generator, start: tuple, spec: LookSpec) -> set[str]:
    """Pose ``world`` (whose ``start_state`` is ``start``) as at the look with a random share of its items
    already in the basket; returns the ids of those on the shelf."""
    from hirobot_sim.expert import DRIVE_STOPS, home_configuration

    qpos, ctrl, attached = start
    world.data.qpos[:] = qpos
    world.data.ctrl[:] = ctrl
    world.data.qvel[:] = 0.0
    world.attached = dict(attached)
    world.held = [None] * len(world.arms)
    objects = [o.id for o in world.layout.objects]
    share = 0.0 if rng.random() < 0.5 else rng.uniform(0.0, 1.0)  # the first look takes none
    taken = [o for o in objects if rng.random() < share]
    stop = DRIVE_STOPS[spec.drive]
    world.set_base_pose(stop[0] + rng.normal(0, BASE_NOISE_M), stop[1] + rng.normal(0, BASE_NOISE_M),
                        stop[2] + rng.normal(0, BASE_NOISE_RAD))
    put_in_basket(world, taken)
    for arm in range(len(world.arms)):
        q = home_configuration(world, arm)
        world.set_arm_configuration(arm, q + rng.normal(0, ARM_NOISE_RAD, q.shape))
        world.close_gripper(arm, rng.uniform(0.0, MAX_GRIP))
    return {o for o in objects if o not in taken}


def render_shard(domain: str, first_seed: int, layouts: int, views: int, labels: list[str]) -> dict:
    """{images (N, 3, H, W) uint8 (look_image), target (N, K) float32 (1: on the shelf), weight (N, K)}."""
    from hirobot_sim.expert import pick_label
    from hirobot_sim.world import World

    spec = LOOKS[domain]
    index = {label: i for i, label in enumerate(labels)}
    rng = np.random.default_rng(first_seed)
    images, targets = [], []
    for seed in range(first_seed, first_seed + layouts):
        try:
            world = World(domain, seed)
        except RuntimeError:  # a layout that cannot be placed without overlap: there are plenty more
            continue
        start = start_state(world)
        for _ in range(views):
            there = look_view(world, rng, start, spec)
            images.append(look_image(world.render(OVERVIEW_CAMERA[domain]), spec))
            t = np.zeros(len(labels), np.float32)
            for o in there:
                t[index[pick_label(world.layout, o)]] = 1.0
            targets.append(t)
        world.close()
    return {"images": np.stack(images), "target": np.stack(targets), "weight": np.ones((len(targets), len(labels)), np.float32)}


def render(out, domain: str, layouts: int, views: int, workers: int) -> None:
    """Write ``out/{domain}_{first seed}.npz`` shards; those already there are kept (resumable)."""
    from .data import domain_pick_labels

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    labels = sorted(domain_pick_labels(domain))
    (out / "labels.json").write_text(json.dumps({"domain": domain, "labels": labels, "crop": LOOKS[domain].crop}, indent=1))
    jobs = []
    for k in range(math.ceil(layouts / SHARD_LAYOUTS)):
        first = FIRST_SEED + k * SHARD_LAYOUTS
        path = out / f"{domain}_{first}.npz"
        if not path.is_file():
            jobs.append((render_shard, (domain, first, min(SHARD_LAYOUTS, layouts - k * SHARD_LAYOUTS), views, labels), path))
    render_shards(jobs, out, workers)


def load_scenes(folder) -> tuple[dict, list, list]:
    """(what labels.json says, training shards, held-out shards: the last)."""
    folder = pathlib.Path(folder)
    if not (folder / "labels.json").is_file():
        raise SystemExit(f"{folder}: no rendered looks (labels.json); run `python -m hirobot_high.look render --out {folder}`")
    info = json.loads((folder / "labels.json").read_text())
    paths = sorted(folder.glob(f"{info['domain']}_*.npz"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    if len(paths) < 2:
        raise SystemExit(f"{folder} holds {len(paths)} shard(s): training needs at least one besides the held-out last")
    shards = [read_shard(p, f"python -m hirobot_high.look render --out {folder}") for p in paths]
    return info, shards[:-1], shards[-1:]


# --- the trained look at run time --------------------------------------------------------------------
def load_look(path) -> tuple[LookNet, dict]:
    from hirobot_common.checkpoint import load_checkpoint

    return load_checkpoint(path, "hi_look", LookConfig, LookNet, "look", "python -m hirobot_high.look train")


class Look:
    """The look of one domain (LOOKS), loaded from a checkpoint: ``update`` at every decision."""

    def __init__(self, checkpoint, domain: str, threshold: float | None = None):
        """``threshold``: how sure it must be that an item is there to count it seen (None: the checkpoint
        meta's, tuned on closed-loop arrivals of training layouts; an item not seen is never picked)."""
        self.model, self.meta = load_look(checkpoint)
        if self.meta.get("domain") != domain or domain not in LOOKS:
            raise ValueError(f"the look at {checkpoint} is for domain {self.meta.get('domain')!r}, not {domain!r}")
        self.spec = LOOKS[domain]
        self.threshold = self.meta.get("threshold", 0.5) if threshold is None else threshold
        self.labels = list(self.model.cfg.labels)
        if tuple(self.model.cfg.crop) != tuple(self.spec.crop):
            raise ValueError(f"the look at {checkpoint} was trained on crop {self.model.cfg.crop}, not LOOKS' {self.spec.crop}")
        self.seen: set | None = None  # the picks seen at the latest look; None: not looked yet
        self.gone: set = set()         # picks of seen whose put was sent, confirmed off the shelf since

    def see(self, image) -> dict:
        """(H, W, 3) uint8 overview camera -> {pick label: probability that its item is on the shelf}."""
        x = torch.from_numpy(look_image(image, self.spec))[None].float() / 255.0
        with torch.no_grad():
            p = self.model.logits(x)[0].sigmoid()
        return dict(zip(self.labels, p.tolist()))

    def observe(self, image) -> set:
        """Look now: the picks whose items the overview ``image`` shows on the shelf, kept as what was seen."""
        self.seen = {label for label, p in self.see(image).items() if p > self.threshold}
        self.gone = set()
        return self.seen

    def put_since(self, issued) -> set:
        """The picks of the items whose put into the container was issued since the latest drive of the look."""
        from .policy import put_object

        drives = [i for i, c in enumerate(issued) if c == self.spec.drive]
        return {f"pick up the {put_object(c)}" for c in issued[drives[-1] + 1 if drives else 0:]
                if put_object(c) is not None and c.endswith(f" in the {self.spec.container}")}

    def update(self, image, issued, state, holding: bool | None = None) -> set | None:
        """Looks at the overview ``image`` while the latest command ``issued`` is the look's drive and the
        base (``state``'s last three: x, y, yaw) stands at its stop; returns the picks seen at that look
        less those confirmed gone, None before the first look. An item's put sent, it is confirmed gone
        (or back) by a look at each decision where the base still stands at the stop and the gripper
        reports nothing held (``holding`` False: not during the put, whose item is in the hand); away
        from the stop the latest verdict stays. Nothing issued yet: a new task, nothing seen."""
        from hirobot_sim.expert import DRIVE_STOPS, pose_at

        from .policy import base_pose

        if not len(issued):
            self.seen = None
            return None
        base = base_pose(state)
        at_stop = base is not None and bool(pose_at(base, DRIVE_STOPS[self.spec.drive]))
        if at_stop and image is not None and issued[-1] == self.spec.drive:
            self.observe(image)
        elif at_stop and image is not None and holding is False and self.seen is not None:
            put = self.put_since(issued) & self.seen
            now = self.see(image) if put else {}
            self.gone = {pick for pick in put if now[pick] <= self.threshold}
        return None if self.seen is None else self.seen - self.gone


def arrival_frames(domain: str, seeds) -> tuple[list, np.ndarray]:
    """The overview image of the first closed-loop decision with the base at the look's stop (oracle
    commands, the shipped low level) for each seed that gets there, and (N, K) the truth: which of the
    domain's pick labels have an item on the shelf then."""
    from hirobot_sim.expert import DRIVE_STOPS, pick_label, pose_at
    from hirobot_sim.scene import sample_layout

    from . import closed_loop
    from .data import domain_pick_labels

    stop, labels = DRIVE_STOPS[LOOKS[domain].drive], sorted(domain_pick_labels(domain))
    images, truth = [], []
    for seed in seeds:
        layout, first = sample_layout(domain, seed), []

        def on_decision(image, state, *_):
            if not first and pose_at(state[-3:], stop):
                first.append(image)
        scenario = closed_loop.scenarios(domain, layout)[0]["name"]
        closed_loop.run_episode(domain, "oracle", scenario, seed, max_seconds=15, on_decision=on_decision)
        if first:  # nothing is taken before the first arrival: every item of the layout is there
            images.append(first[0])
            truth.append([any(pick_label(layout, o.id) == label for o in layout.objects) for label in labels])
        print(f"seed {seed}: {'arrived' if first else 'did not arrive in 15 s'}", file=sys.stderr, flush=True)
    return images, np.array(truth, dtype=bool).reshape(len(images), len(labels))


def tune(path, domain: str, seeds, thresholds=(0.05, 0.1, 0.2, 0.3, 0.5)) -> tuple[int, dict]:
    """(arrivals, {threshold: (items there not seen, items seen not there)}) on the closed loop's arrivals."""
    look = Look(path, domain)
    images, truth = arrival_frames(domain, seeds)
    p = np.array([[look.see(image)[label] for label in look.labels] for image in images]).reshape(truth.shape)
    return len(images), {th: (int(((p <= th) & truth).sum()), int(((p > th) & ~truth).sum())) for th in thresholds}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="render labelled looks (resumable)")
    r.add_argument("--out", required=True)
    r.add_argument("--domain", default="grocery", choices=sorted(LOOKS))
    r.add_argument("--layouts", type=int, default=3000)
    r.add_argument("--views", type=int, default=2, help="looks per layout")
    r.add_argument("--workers", type=int, default=2)
    t = sub.add_parser("train", help="train the look's net (resumable)")
    t.add_argument("--scenes", required=True)
    t.add_argument("--out", required=True)
    t.add_argument("--steps", type=int, default=1500)
    t.add_argument("--batch-size", type=int, default=32)
    t.add_argument("--config", default="{}", help="JSON overrides of LookConfig fields")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=0)
    u = sub.add_parser("tune", help="its threshold, on closed-loop arrivals of training layouts")
    u.add_argument("--look", required=True)
    u.add_argument("--domain", default="grocery", choices=sorted(LOOKS))
    u.add_argument("--first-seed", type=int, default=100, help="training layouts (0-299), not the evaluation's 1000+")
    u.add_argument("--layouts", type=int, default=30)
    u.add_argument("--write", action="store_true", help="store the threshold with the fewest errors in the checkpoint's meta")
    args = ap.parse_args(argv)
    if args.cmd == "tune":
        seeds = range(args.first_seed, args.first_seed + args.layouts)
        arrivals, errors = tune(args.look, args.domain, seeds)
        print(f"{arrivals} of {len(seeds)} layouts arrived at the stop")
        for th, (missed, phantom) in errors.items():
            print(f"threshold {th}: {missed} items there not seen, {phantom} seen not there")
        # the fewest errors; of equals the highest threshold, the one nearest a calibrated 0.5
        best = min(errors, key=lambda th: (sum(errors[th]), -th))
        if args.write:
            config = pathlib.Path(args.look) / "config.json"
            doc = json.loads(config.read_text())
            doc["meta"].update(threshold=best, threshold_errors={str(th): e for th, e in errors.items()},
                               threshold_seeds=[seeds.start, seeds.stop - 1], threshold_arrivals=arrivals)
            config.write_text(json.dumps(doc, indent=2))
            print(f"threshold {best} written to {config}")
        return 0
    if args.cmd == "render":
        render(args.out, args.domain, args.layouts, args.views, args.workers)
        return 0

    from hirobot_common.checkpoint import save_checkpoint
    from hirobot_common.training import train

    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    info, train_shards, held = load_scenes(args.scenes)
    cfg = LookConfig(labels=info["labels"], crop=info["crop"], **json.loads(args.config))
    model = LookNet(cfg)
    data = Scenes(train_shards)
    print(f"{len(data)} training looks, {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters", file=sys.stderr)

    def save(ema, step):
        scores = evaluate_scenes(ema, held[0])
        print(f"step {step}: held-out looks {json.dumps(scores)}", file=sys.stderr, flush=True)
        save_checkpoint(ema, args.out, "hi_look", meta={"step": step, "domain": info["domain"], "looks": len(data),
                                                       "held_out": scores})

    train(model, data, cfg, args.out, save, steps=args.steps, batch_size=args.batch_size, seed=args.seed,
          save_every=250, title="on-the-shelf BCE")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
