"""Pretraining the high level's eyes on simulated scenes: the scenes' labels are the truth of what
MuJoCo shows, the pretraining runs end to end, and the VLM keeps the pretrained encoder frozen."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hirobot_high import vision_pretrain
from hirobot_high.data import domain_pick_labels, scene_labels
from hirobot_high.intent import natural_destination
from hirobot_sim.expert import pick_label
from hirobot_sim.scene import DOMAINS
from hirobot_sim.world import World


@pytest.mark.parametrize("domain", DOMAINS)
def test_a_random_view_puts_away_exactly_the_objects_it_says_are_done(domain):
    world = World(domain, vision_pretrain.FIRST_SEED + 7)
    start = vision_pretrain.start_state(world)
    rng = np.random.default_rng(0)
    seen_done = seen_left = seen_held = 0
    for _ in range(24):
        remaining = vision_pretrain.random_view(world, rng, start)
        for o in world.layout.objects:
            if o.id in remaining:  # where the layout put it
                assert np.linalg.norm(world.position(o.id)[:2] - np.array(o.pos[:2])) < 0.03, o.id
                seen_left += 1
            elif o.id in world.held:  # taken: in that gripper, closed on it
                arm = world.held.index(o.id)
                assert np.linalg.norm(world.position(o.id) - world.grip_position(arm)) < 0.005
                assert world.state()[7 * arm + 6] > 0.5
                seen_held += 1
            else:
                assert world.in_container(o.id, natural_destination(world.layout, o.id)), (o.id, world.position(o.id))
                seen_done += 1
    assert seen_done and seen_left and (seen_held or domain == "grocery")  # the shelf is mostly out of IK's reach
    world.close()


def test_rendered_shards_label_each_image_with_its_own_domains_objects():
    labels = scene_labels(DOMAINS)
    shard = vision_pretrain.render_shard("table_bussing", vision_pretrain.FIRST_SEED, 2, 3, 64, labels)
    assert shard["images"].shape == (6, 3, 64, 64) and shard["images"].dtype == np.uint8
    mine = np.array([label in domain_pick_labels("table_bussing") for label in labels])
    assert (shard["weight"][:, mine] == 1).all() and (shard["weight"][:, ~mine] == 0).all()
    assert not shard["target"][:, ~mine].any()
    world = World("table_bussing", vision_pretrain.FIRST_SEED)
    there = {labels.index(pick_label(world.layout, o.id)) for o in world.layout.objects}
    assert set(np.nonzero(shard["target"][:3].max(0))[0]) <= there  # the first layout's views name only its objects
    world.close()


def test_pretraining_runs_end_to_end_and_the_vlm_keeps_the_encoder_frozen(tmp_path, monkeypatch):
    from hirobot_high.configuration_hi_vlm import HiVLMConfig
    from hirobot_high.modeling_hi_vlm import HiVLM

    from test_high_model import SKILLS, UTTERANCES, sample
    from hirobot_high.data import build_vocab, collate, encoder

    monkeypatch.setattr(vision_pretrain, "SHARD_LAYOUTS", 1)  # two shards per domain: one to train, one held out
    scenes, out = tmp_path / "scenes", tmp_path / "vision"
    assert vision_pretrain.main(["render", "--out", str(scenes), "--layouts", "2,2,2", "--views", "2",
                                 "--image-size", "32", "--workers", "1"]) == 0
    small = '{"image_size": 32, "image_grid": 2, "d_model": 64, "n_heads": 4}'
    assert vision_pretrain.main(["train", "--scenes", str(scenes), "--out", str(out), "--steps", "4",
                                 "--batch-size", "4", "--config", small]) == 0
    vision = vision_pretrain.load_vision(out)
    assert list(vision.cfg.scene_labels) == scene_labels(DOMAINS)

    vocab = build_vocab(SKILLS + UTTERANCES)
    cfg = HiVLMConfig(vocab=vocab, scene_labels=vision.cfg.scene_labels, freeze_vision=True, image_size=32,
                      image_grid=2, d_model=64, n_heads=4, layers=2)
    model = HiVLM(cfg, encoder().word.weight[torch.tensor(vocab)].detach())
    for part in vision_pretrain.VISION_PARTS:
        getattr(model, part).load_state_dict(getattr(vision, part).state_dict())
    before = {k: v.clone() for k, v in model.state_dict().items()}
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    loss, _ = model(collate([sample(cfg, [["user", "clean the table"]], SKILLS[0], UTTERANCES[0], seed=i) for i in range(4)]))
    loss.backward()
    opt.step()
    after = model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and not {k for k in changed if k.split(".")[0] in vision_pretrain.VISION_PARTS}

    # the head alone, trained again on that encoder, goes into the trained VLM; nothing else changes
    from hirobot_common.checkpoint import save_checkpoint
    from hirobot_high.policy import load_high_level

    head_only = tmp_path / "head_only"
    assert vision_pretrain.main(["train", "--scenes", str(scenes), "--out", str(head_only), "--steps", "3",
                                 "--batch-size", "4", "--init", str(out), "--head-only"]) == 0
    new_head = vision_pretrain.load_vision(head_only).state_dict()
    old_head = vision.state_dict()
    assert all(torch.equal(new_head[k], old_head[k]) for k in new_head if k.startswith("image_encoder."))
    assert not all(torch.equal(new_head[k], old_head[k]) for k in new_head if k.startswith("scene_head."))
    save_checkpoint(model, tmp_path / "vlm", "hi_vlm", meta={"skills": {"table_bussing": SKILLS}})
    assert vision_pretrain.main(["install-head", "--vision", str(head_only), "--vlm", str(tmp_path / "vlm"),
                                 "--out", str(tmp_path / "vlm_new")]) == 0
    installed = load_high_level(tmp_path / "vlm_new")[0].state_dict()
    for k, v in model.state_dict().items():
        assert torch.equal(installed[k], new_head[k] if k.startswith("scene_head.") else v), k
    with pytest.raises(SystemExit, match="not the one"):  # a head of another encoder
        other = tmp_path / "other"
        assert vision_pretrain.main(["train", "--scenes", str(scenes), "--out", str(other), "--steps", "2",
                                     "--batch-size", "4", "--config", small, "--seed", "1"]) == 0
        vision_pretrain.install_head(other, tmp_path / "vlm", tmp_path / "x")


def test_missing_scenes_or_a_wrong_checkpoint_fail_clearly(tmp_path):
    from hirobot_common.checkpoint import CheckpointError

    with pytest.raises(SystemExit, match="no rendered scenes"):
        vision_pretrain.main(["train", "--scenes", str(tmp_path), "--out", str(tmp_path / "o")])
    with pytest.raises(CheckpointError, match="no pretrained vision checkpoint"):
        vision_pretrain.load_vision(tmp_path)
    # a shard cut short (a crash mid-write from an older copy, a full disk): named, with the way out
    (tmp_path / "labels.json").write_text(json.dumps(scene_labels(DOMAINS)))
    (tmp_path / f"sandwich_{vision_pretrain.FIRST_SEED}.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(SystemExit, match="sandwich_100000.npz cannot be read.*render"):
        vision_pretrain.load_shards(tmp_path)


def test_detection_scores_rank_and_threshold_like_their_definitions():
    detection_scores = vision_pretrain.detection_scores
    positive = np.array([True, True, False, False, True])
    perfect = detection_scores(np.array([0.9, 0.8, 0.1, 0.2, 0.7]), positive)
    assert perfect == {"auc": 1.0, "accuracy": 1.0, "f1": 1.0}
    # one negative (0.85) outranks two of the three positives; it and the 0.4 positive are wrong at 0.5
    mixed = detection_scores(np.array([0.9, 0.6, 0.85, 0.2, 0.4]), positive)
    assert mixed["auc"] == round(4 / 6, 4) and mixed["accuracy"] == 0.6
    assert mixed["f1"] == round(2 * 2 / (2 * 2 + 1 + 1), 4)
