"""The look at the grocery shelf on arrival (hirobot_high.look): its rendered views hold the truth of what
MuJoCo shows, training runs end to end, the shipped look sees held-out shelves, and the runner then
picks only what it saw and has not put in the basket since."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from hirobot_high import look as look_mod  # noqa: E402
from hirobot_high.configuration_hi_vlm import OVERVIEW_CAMERA  # noqa: E402
from hirobot_high.data import domain_pick_labels  # noqa: E402
from hirobot_high.vision_pretrain import auc, put_in_basket, start_state  # noqa: E402
from hirobot_sim.expert import SHELF_STOP, pick_label, pose_at  # noqa: E402
from hirobot_sim.world import World  # noqa: E402

SPEC = look_mod.LOOKS["grocery"]
LABELS = sorted(domain_pick_labels("grocery"))


def test_the_look_is_taken_on_arrival_and_an_item_put_leaves_it_once_a_look_confirms_it_gone():
    """Look.update looks while the latest command is the drive to the shelf and the base stands at its
    stop, and keeps what it saw (the arms then hide the shelf); an item whose put was sent leaves the
    list when a look at the stop with the gripper empty no longer sees it, and comes back if a later one
    does (a put that missed); nothing issued: a new task."""
    look = look_mod.Look("checkpoints/look_grocery", "grocery")
    world = World("grocery", 1003)
    there = look_mod.look_view(world, np.random.default_rng(3), start_state(world), SPEC)
    before = world.render(OVERVIEW_CAMERA["grocery"])
    at_stop, short = np.concatenate([np.zeros(14), SHELF_STOP]), np.concatenate([np.zeros(14), [0.4, 0.0, 0.0]])
    drive = SPEC.drive
    assert look.update(before, [drive], short) is None  # not there yet
    seen = look.update(before, [drive], at_stop)
    assert seen == look.observe(before) and len(seen) >= 2
    taken = next(o for o in sorted(there) if pick_label(world.layout, o) in seen)
    pick = pick_label(world.layout, taken)
    put_in_basket(world, [taken])
    after = world.render(OVERVIEW_CAMERA["grocery"])
    world.close()
    assert look.update(after, [drive, "pick up the juice"], at_stop, holding=False) == seen  # no put sent: kept
    issued = [drive, pick, f"put the {pick[len('pick up the '):]} in the basket"]
    assert look.update(after, issued, at_stop, holding=True) == seen  # the put under way: the item is in the hand
    assert look.update(after, issued, at_stop, holding=None) == seen  # no gripper reading: nothing confirmed
    assert look.update(after, issued, at_stop, holding=False) == seen - {pick}
    assert look.update(before, issued, short, holding=False) == seen - {pick}  # away from the stop: the verdict stays
    assert look.update(before, issued, at_stop, holding=False) == seen  # back on the shelf: to pick again
    assert look.update(after, issued + [drive], at_stop) == look.observe(after)  # a new drive there: a new look
    assert look.update(after, [drive], None) == look.seen  # no state: not known to be there
    assert look.update(after, [], at_stop) is None  # a new task


def test_a_look_view_stands_at_the_stop_with_exactly_the_items_it_names_on_the_shelf():
    world = World("grocery", look_mod.FIRST_SEED + 3)
    start = start_state(world)
    rng = np.random.default_rng(0)
    on_shelf = in_basket = 0
    for _ in range(12):
        there = look_mod.look_view(world, rng, start, SPEC)
        assert pose_at(world.base_pose(), SHELF_STOP, 0.1, 0.2)
        for o in world.layout.objects:
            if o.id in there:
                assert np.linalg.norm(world.position(o.id)[:2] - np.array(o.pos[:2])) < 0.03, o.id
                on_shelf += 1
            else:
                assert world.in_container(o.id, "basket"), (o.id, world.position(o.id))
                in_basket += 1
    assert on_shelf and in_basket
    image = look_mod.look_image(world.render(OVERVIEW_CAMERA["grocery"]), SPEC)
    top, bottom, left, right = SPEC.crop
    assert image.shape == (3, bottom - top, right - left) and image.dtype == np.uint8
    world.close()


def test_the_look_trains_end_to_end_and_reloads_bit_exactly(tmp_path, monkeypatch):
    monkeypatch.setattr(look_mod, "SHARD_LAYOUTS", 1)  # two shards: one to train, one held out
    scenes, out = tmp_path / "scenes", tmp_path / "look"
    assert look_mod.main(["render", "--out", str(scenes), "--layouts", "2", "--views", "3", "--workers", "1"]) == 0
    info, train, held = look_mod.load_scenes(scenes)
    assert info["labels"] == LABELS and len(train) == 1 and len(held) == 1 and train[0]["images"].shape[0] == 3
    world = World("grocery", look_mod.FIRST_SEED)
    kinds = {LABELS.index(pick_label(world.layout, o.id)) for o in world.layout.objects}
    world.close()
    assert set(np.nonzero(train[0]["target"].max(0))[0]) <= kinds  # only the layout's own items are ever there
    assert look_mod.main(["train", "--scenes", str(scenes), "--out", str(out), "--steps", "3", "--batch-size", "2",
                          "--config", '{"widths": [8, 8, 8, 8]}']) == 0
    a, meta = look_mod.load_look(out)
    b, _ = look_mod.load_look(out)
    assert meta["domain"] == "grocery" and tuple(a.cfg.crop) == SPEC.crop
    # the EMA weights carry the batch norms' statistics of training, not their initial 0 / 1
    norms = [m for m in a.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert norms and all(m.running_mean.abs().sum() > 0 and not torch.equal(m.running_var, torch.ones_like(m.running_var))
                         for m in norms)
    x = torch.from_numpy(held[0]["images"]).float() / 255.0
    assert torch.equal(a.logits(x), b.logits(x)) and a.logits(x).shape == (len(x), len(LABELS))


def test_a_missing_or_foreign_look_fails_clearly(tmp_path):
    from hirobot_common.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="no look checkpoint"):
        look_mod.Look(tmp_path, "grocery")
    with pytest.raises(SystemExit, match="no rendered looks"):
        look_mod.main(["train", "--scenes", str(tmp_path), "--out", str(tmp_path / "o")])
    with pytest.raises(ValueError, match="for domain 'grocery', not 'sandwich'"):
        look_mod.Look("checkpoints/look_grocery", "sandwich")
    (tmp_path / "labels.json").write_text(json.dumps({"domain": "grocery", "labels": LABELS, "crop": SPEC.crop}))
    for first in (look_mod.FIRST_SEED, look_mod.FIRST_SEED + look_mod.SHARD_LAYOUTS):
        (tmp_path / f"grocery_{first}.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(SystemExit, match="grocery_600000.npz cannot be read.*render"):
        look_mod.load_scenes(tmp_path)


def held_out_looks(seeds) -> tuple[list, np.ndarray]:
    """Overview images at the shelf stop of held-out layouts (the evaluation's seeds), each with a random
    share of its items in the basket, and (N, K) whether each item kind is on the shelf."""
    rng = np.random.default_rng(1)
    images, truth = [], []
    for seed in seeds:
        world = World("grocery", seed)
        there = look_mod.look_view(world, rng, start_state(world), SPEC)
        images.append(world.render(OVERVIEW_CAMERA["grocery"]))
        truth.append([any(pick_label(world.layout, o) == label for o in there) for label in LABELS])
        world.close()
    return images, np.array(truth)


def test_the_shipped_look_sees_which_items_held_out_shelves_hold():
    look = look_mod.Look("checkpoints/look_grocery", "grocery")
    images, truth = held_out_looks(range(1000, 1040))
    p = np.array([[look.see(image)[label] for label in LABELS] for image in images])
    assert auc(p.ravel(), truth.ravel()) > 0.95
    assert ((p > 0.5) == truth).mean() > 0.9


def test_the_runner_picks_only_what_the_look_saw_and_has_not_put_away():
    """With the base at the shelf stop, a drink due ("get all the drinks"): every pick the runner asks for
    is of an item the look saw there, then too once one is in the basket. Without the look the same VLM
    asks for a drink the look did not see (the juice, in 4 of these 8)."""
    from hirobot_high.policy import HighLevelRunner

    runner = HighLevelRunner("checkpoints/high", "grocery", look="checkpoints/look_grocery")
    blind = HighLevelRunner("checkpoints/high", "grocery")
    images, _ = held_out_looks(range(1040, 1048))
    unseen_picks = 0
    for seed, image in zip(range(1040, 1048), images):
        world = World("grocery", seed)
        world.set_base_pose(*SHELF_STOP)
        state = world.state()
        world.close()
        turns = [["user", "get all the drinks"], ["robot", "Sure, I'll get all the drinks."], ["command", "go to the shelf"]]
        d = runner.decide(image, turns, state=state, holding=False)
        seen = set(runner.look.seen)
        unseen_picks += blind.decide(image, turns, state=state, holding=False).command not in seen
        assert seen == {label for label, p in runner.look.see(image).items() if p > runner.look.threshold}
        assert not d.command.startswith("pick up the ") or d.command in seen | {"pick up the basket"}
        if d.command in seen:  # picked and put away: still only what the look saw
            item = d.command[len("pick up the "):]
            turns += [["command", d.command], ["command", f"put the {item} in the basket"]]
            again = runner.decide(image, turns, state=state, holding=False).command
            assert not again.startswith("pick up the ") or again in seen | {"pick up the basket"}
    assert unseen_picks


def test_tuning_counts_the_looks_errors_on_a_closed_loop_arrival():
    """look tune: the real closed loop (oracle commands, the shipped low level) drives to the shelf, and
    at each threshold the items there not seen and those seen not there are counted against the layout;
    a higher threshold sees no more."""
    from hirobot_sim.scene import sample_layout

    kinds = {pick_label(sample_layout("grocery", 100), o.id) for o in sample_layout("grocery", 100).objects}
    arrivals, errors = look_mod.tune("checkpoints/look_grocery", "grocery", [100])
    assert arrivals == 1
    missed = [errors[th][0] for th in sorted(errors)]
    phantom = [errors[th][1] for th in sorted(errors)]
    assert missed == sorted(missed) and phantom == sorted(phantom, reverse=True)
    assert max(missed) <= len(kinds) and max(phantom) <= len(LABELS) - len(kinds)
    assert missed[-1] + phantom[-1] < len(LABELS) / 2  # mostly seen right


def test_the_offline_evaluation_replays_the_confirmation_at_the_demos_last_frame_at_the_shelf(tmp_path):
    """evaluate.look_as_arrived, at a frame after the base left the shelf: the arrival's look, less the
    items whose puts are done and which the last frame at the stop no longer shows (all of them: a
    demo's puts land); nothing cut before the base has left, or without the gripper's reading."""
    from types import SimpleNamespace

    from hirobot_high.data import frame_state, planned_segments
    from hirobot_high.evaluate import look_as_arrived
    from hirobot_sim.episodes import DemoDataset, record_episode

    assert record_episode("grocery", 1003, tmp_path, primitive_prob=0.0)["success"]
    ep = DemoDataset(tmp_path, domain="grocery").episode(0)
    policy = SimpleNamespace(look=look_mod.Look("checkpoints/look_grocery", "grocery"))
    at_stop = [f for f in range(len(ep.image_steps)) if pose_at(frame_state(ep, f)[-3:], SHELF_STOP)]
    done = next(done for _, seg, done, _ in planned_segments(ep) if seg["label"] == "go to the table")
    later = at_stop[-1] + 3  # driving to the table
    assert later < len(ep.image_steps) and not pose_at(frame_state(ep, later)[-3:], SHELF_STOP)
    put = {c.replace("put the ", "pick up the ").replace(" in the basket", "") for c in done if c.endswith(" in the basket")}
    assert put
    look_as_arrived(policy, ep, "grocery", later, done)
    arrived = set(policy.look.seen)
    assert put <= arrived and policy.look.gone == put
    assert policy.look.update(None, done, frame_state(ep, later), holding=False) == arrived - put
    look_as_arrived(policy, ep, "grocery", later, done, gripper_feedback=False)
    assert policy.look.gone == set()
    look_as_arrived(policy, ep, "grocery", at_stop[-1], done)  # still at the stop: the runner's own look decides
    assert policy.look.gone == set()
