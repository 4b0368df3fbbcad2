"""Low-level training end to end on real episodes: samples, DDP with 2 gloo processes, resume,
checkpoints that reload bit-exactly and fail clearly when broken."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from hirobot_low.checkpoint import CheckpointError, load_policy, save_checkpoint
from hirobot_low.configuration_flow_vla import FlowVLAConfig
from hirobot_low.modeling_flow_vla import FlowVLA

TINY = {"d_model": 32, "n_heads": 2, "prefix_layers": 1, "expert_layers": 1, "image_size": 32, "image_grid": 2,
        "horizon": 10, "warmup_steps": 2}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from hirobot_sim.episodes import record_episode

    root = tmp_path_factory.mktemp("demos")
    for seed in (1, 2):
        assert record_episode("table_bussing", seed, root)["success"]
    return root


def test_samples_pad_the_chunk_past_the_episode_end(demos):
    from hirobot_low.data import ChunkSamples
    from hirobot_sim.episodes import DemoDataset

    ep = DemoDataset(demos).episode(0)
    cfg = FlowVLAConfig(**TINY, segment_start_boost=0)
    data = ChunkSamples([ep], cfg, {lab: torch.zeros(384) for lab in set(ep.labels)})
    last = data[len(data) - 1]
    assert last["images"].shape == (2, 3, 32, 32) and last["actions"].shape == (10, 7)
    assert last["action_valid"].tolist() == [True] + [False] * 9
    assert torch.equal(last["actions"][-1], torch.from_numpy(ep.action[-1]))
    first = data[0]
    assert first["action_valid"].all() and torch.equal(first["actions"], torch.from_numpy(ep.action[:10]))


def test_a_demo_whose_actions_lie_far_off_the_rest_is_named(demos):
    """A flipped wrist in one demo (actions ~500 standard deviations off) dominated the loss of every
    batch it was in; the samples name such an episode's seed."""
    from hirobot_low.data import ChunkSamples
    from hirobot_sim.episodes import DemoDataset

    ds = DemoDataset(demos)
    eps = [ds.episode(i) for i in range(len(ds))]
    cfg = FlowVLAConfig(**TINY)
    data = ChunkSamples(eps, cfg, {lab: torch.zeros(384) for ep in eps for lab in set(ep.labels)})
    stats = data.statistics()
    assert data.outliers(stats["action_mean"], stats["action_std"]) == []
    data.actions[1][40:120, 4] -= 3.1  # the wrist roll of the second demo rolled over for a while
    flagged = data.outliers(stats["action_mean"], stats["action_std"])
    assert [seed for seed, _ in flagged] == [eps[1].seed] and flagged[0][1] > 50
    n, own = len(data), sum(e == 1 for e, _ in data.index)
    assert data.leave_out([eps[1].seed]) == own > 0 and len(data) == n - own
    assert {e for e, _ in data.index} == set(range(len(eps))) - {1}  # what a batch can draw


def test_samples_oversample_segment_starts_and_know_where_the_named_object_is(demos):
    import collections

    from hirobot_low.data import ChunkSamples
    from hirobot_sim.episodes import DemoDataset
    from hirobot_sim.scene import fixed_camera, project_to_camera, sample_layout

    ep = DemoDataset(demos).episode(0)
    cfg = FlowVLAConfig(**{**TINY, "cameras": ("front", "wrist"), "keypoint_camera": "front"})
    seen = []
    data = ChunkSamples(iter([ep]), cfg, lambda labels: seen.append(labels) or {lab: torch.zeros(384) for lab in labels})
    assert seen == [sorted(set(ep.labels))]               # the text table is built from every label, once
    drawn = collections.Counter(k for _, k in data.index)
    seg = ep.segments[0]
    assert drawn[seg["start"]] == 1 + cfg.segment_start_boost and drawn[seg["start"] + cfg.segment_start_steps] == 1
    assert len(data) == ep.num_steps + cfg.segment_start_boost * sum(
        min(cfg.segment_start_steps, s["end"] - s["start"]) for s in ep.segments)
    # a pick's sample points at the object the label names, in the front camera
    layout = sample_layout("table_bussing", ep.seed)
    pick = next(s for s in ep.segments if s["label"].startswith("pick up"))
    obj = next(o for o in layout.objects if pick["label"] == f"pick up the {o.color} {o.kind}")
    sample = data[data.index.index((0, pick["start"]))]
    expected = project_to_camera(fixed_camera("table_bussing", "front"), obj.pos)
    assert sample["target_pixel_valid"] and torch.allclose(sample["target_pixel"], torch.tensor(expected, dtype=torch.float32))
    assert sample["target_valid"] and torch.allclose(sample["target_xyz"], torch.tensor(obj.pos, dtype=torch.float32))


def test_a_label_that_names_either_of_two_objects_points_at_the_one_its_gripper_took(tmp_path):
    """'pick up one slice of bread' names both slices: each of its two segments in a sandwich demo is
    trained toward the slice the plan took at that point (the first, then the other), found from where
    the grip site was when the segment ended."""
    from hirobot_low.data import ChunkSamples
    from hirobot_sim.episodes import DemoDataset, record_episode
    from hirobot_sim.expert import plan
    from hirobot_sim.scene import sample_layout

    assert record_episode("sandwich", 3, tmp_path, primitive_prob=0.0)["success"]
    ep = DemoDataset(tmp_path).episode(0)
    cfg = FlowVLAConfig(**{**TINY, "cameras": ("base",), "keypoint_camera": "base", "state_dim": 14, "action_dim": 14})
    data = ChunkSamples([ep], cfg, {lab: torch.zeros(384) for lab in set(ep.labels)})
    layout = sample_layout("sandwich", ep.seed)
    planned = [layout.object(s[2]).pos for s in plan(layout, ep.task) if s[0] == "pick up one slice of bread"]
    segments = [s for s in ep.segments if s["label"] == "pick up one slice of bread"]
    assert len(segments) == len(planned) == 2 and planned[0] != planned[1]
    for seg, pos in zip(segments, planned):
        sample = data[data.index.index((0, seg["start"]))]
        assert sample["target_valid"] and torch.allclose(sample["target_xyz"], torch.tensor(pos, dtype=torch.float32))


def test_a_mobile_base_learns_the_target_in_its_own_frame_and_fixed_arms_in_the_world():
    """Grocery's state ends with the base's x, y, yaw: the target head is trained on the point as the
    base sees it (a point 1 m along +y from a base turned to face +y is 1 m ahead of it); the arms-only
    states of the other domains keep world coordinates."""
    from hirobot_low.data import target_fields
    from hirobot_sim.scene import base_dims

    point = np.array([1.0, 1.5, 0.8])
    grocery = np.zeros(17)
    grocery[base_dims(2)] = [1.0, 0.5, np.pi / 2]
    ahead = target_fields(point, grocery, None, None)
    assert torch.allclose(ahead["target_xyz"], torch.tensor([1.0, 0.0, 0.8]), atol=1e-6)
    for arms_only in (np.zeros(7), np.zeros(14)):
        assert torch.allclose(target_fields(point, arms_only, None, None)["target_xyz"], torch.tensor(point, dtype=torch.float32))
    assert not target_fields(None, grocery, None, None)["target_valid"]


def test_the_basket_an_item_is_put_in_is_where_the_base_carries_it(tmp_path):
    """The basket rides on grocery's base, its layout position given in the base's frame: a put's target
    is that point wherever the base has driven (at the shelf, 0.74 m from where the layout's number
    would put it as a world point), and the wrist pixel is taken from the same world point."""
    from hirobot_low.data import ChunkSamples
    from hirobot_sim.episodes import DemoDataset, record_episode
    from hirobot_sim.scene import base_dims, sample_layout

    assert record_episode("grocery", 5, tmp_path, primitive_prob=0.0)["success"]
    ep = DemoDataset(tmp_path).episode(0)
    cfg = FlowVLAConfig(**{**TINY, "cameras": ("base", "left_wrist", "right_wrist"), "keypoint_camera": "base",
                           "wrist_keypoint_cameras": ("left_wrist", "right_wrist"), "state_dim": 17, "action_dim": 16})
    data = ChunkSamples([ep], cfg, {lab: torch.zeros(384) for lab in set(ep.labels)})
    basket = torch.tensor(sample_layout("grocery", 5).container("basket").pos, dtype=torch.float32)
    puts = [s for s in ep.segments if s["label"].endswith("in the basket")]
    assert puts
    for seg in puts:
        assert np.linalg.norm(ep.state[seg["start"], base_dims(2)][:2]) > 0.5  # driven to the shelf
        for k in (seg["start"], seg["end"] - 1):
            sample = data[data.index.index((0, k))]
            assert sample["target_valid"] and torch.allclose(sample["target_xyz"], basket, atol=1e-4), sample["target_xyz"]


def test_posed_grounding_samples_teach_where_the_named_object_is_and_no_actions(demos):
    """Grounding-only samples: a training layout with the arm posed as in a demo state, a pick command
    whose target is that object (also in the wrist camera, where it is in view), and no action
    supervision: the flow loss of a batch of them is zero while the grounding losses are not."""
    from hirobot_low.data import ChunkSamples, Mixed, PosedGroundingSamples
    from hirobot_sim.episodes import DemoDataset
    from hirobot_sim.expert import pick_label
    from hirobot_sim.scene import fixed_camera, project_to_camera, sample_layout

    ep = DemoDataset(demos).episode(0)
    cfg = FlowVLAConfig(**{**TINY, "cameras": ("front", "wrist"), "keypoint_camera": "front",
                           "wrist_keypoint_cameras": ("wrist",)})
    demo = ChunkSamples([ep], cfg, {lab: torch.zeros(384) for lab in set(ep.labels)})
    posed = PosedGroundingSamples("table_bussing", [1, 2], ep.state[::100], cfg,
                                  lambda labels: {lab: torch.ones(384) for lab in labels}, n=6)
    assert len(posed) == 6
    layouts = {s: sample_layout("table_bussing", s) for s in (1, 2)}
    for i in range(len(posed)):
        sample = posed[i]
        assert not sample["action_valid"].any() and sample["images"].shape == (2, 3, 32, 32)
        where = [o.pos for lay in layouts.values() for o in lay.objects if pick_label(lay, o.id) == posed.labels[i]]
        assert any(np.allclose(sample["target_xyz"].numpy(), p, atol=0.01) for p in where)
        expected = project_to_camera(fixed_camera("table_bussing", "front"), sample["target_xyz"].numpy())
        assert torch.allclose(sample["target_pixel"], torch.tensor(expected, dtype=torch.float32))
        assert sample["state"][6] == 0.0  # the gripper open, as at the start of a pick
    batch = torch.utils.data.default_collate([posed[i] for i in range(len(posed))])
    _, info = FlowVLA(cfg)(batch)
    assert info["loss"] == 0.0 and info["target_loss"] > 0.0 and info["keypoint_loss"] > 0.0
    mixed = Mixed(demo, posed, share=0.25)
    assert len(mixed) == len(demo) + round(len(demo) / 3)
    assert torch.equal(mixed[len(demo)]["images"], posed[0]["images"])


def test_grounding_samples_on_new_layouts_start_half_their_picks_from_the_ready_pose(demos):
    """``train --posed-layouts``: layouts no demo or held-out episode has, half the samples posed at the
    ready pose (where the runner starts every pick), the others at demo states."""
    from hirobot_low.data import GROUNDING_SEED, PosedGroundingSamples
    from hirobot_sim.episodes import DemoDataset
    from hirobot_sim.expert import pick_label
    from hirobot_sim.scene import sample_layout

    ep = DemoDataset(demos).episode(0)
    cfg = FlowVLAConfig(**{**TINY, "cameras": ("front", "wrist"), "keypoint_camera": "front",
                           "wrist_keypoint_cameras": ("wrist",)})
    ready = ep.state[0].copy()
    ready[:6] += 0.1  # a pose no demo state has
    seeds = range(GROUNDING_SEED, GROUNDING_SEED + 4)
    posed = PosedGroundingSamples("table_bussing", seeds, ep.state[::100], cfg,
                                  lambda labels: {lab: torch.ones(384) for lab in labels}, n=40, ready_state=ready)
    at_ready = [bool(np.allclose(posed[i]["state"][:6].numpy(), ready[:6])) for i in range(len(posed))]
    assert 10 <= sum(at_ready) <= 30
    labels = {pick_label(lay, o.id) for lay in map(lambda s: sample_layout("table_bussing", s), seeds) for o in lay.objects}
    assert set(posed.labels) <= labels and len(set(posed.labels)) > 3


def test_grocery_grounding_samples_stand_the_base_at_the_shelf_where_its_items_are_picked():
    """A mobile base's grounding samples are posed near the shelf stop, where every item pick is: demo
    states elsewhere (home, the table) are passed over, and the ready half stands the base anywhere a
    drive to the shelf may end, not at the ready state's home. The target is the item in the base's
    frame, half a metre ahead. With no demo state near the shelf there is nothing to pose: a clear error."""
    from hirobot_low.data import GROUNDING_SEED, PosedGroundingSamples
    from hirobot_sim.expert import SHELF_STOP, TABLE_STOP, pose_at
    from hirobot_sim.scene import base_dims

    base = base_dims(2)
    states = np.zeros((3, 17), np.float32)  # the first stands at home, where the demos start
    states[1, base], states[2, base] = (0.8, 0.05, 0.1), TABLE_STOP
    cfg = FlowVLAConfig(**{**TINY, "cameras": ("base", "left_wrist", "right_wrist"), "keypoint_camera": "base",
                           "wrist_keypoint_cameras": ("left_wrist", "right_wrist"), "state_dim": 17, "action_dim": 16})
    table = lambda labels: {lab: torch.ones(384) for lab in labels}  # noqa: E731
    seeds = range(GROUNDING_SEED, GROUNDING_SEED + 2)
    posed = PosedGroundingSamples("grocery", seeds, states, cfg, table, n=16, ready_state=states[0])
    bases = np.array([posed[i]["state"][base].numpy() for i in range(len(posed))])
    from_demo = np.isclose(bases, states[1, base]).all(1)
    assert 0 < from_demo.sum() < len(posed)
    assert pose_at(bases[~from_demo], SHELF_STOP).all()
    assert len({tuple(b) for b in bases[~from_demo]}) == (~from_demo).sum()  # spread over the tolerance
    ahead = np.array([posed[i]["target_xyz"].numpy() for i in range(len(posed))])
    assert ((ahead[:, 0] > 0.4) & (ahead[:, 0] < 0.6)).all() and (np.abs(ahead[:, 1]) < 0.4).all(), ahead
    with pytest.raises(ValueError, match="near the shelf stop"):
        PosedGroundingSamples("grocery", seeds, states[[0, 2]], cfg, table, n=2, ready_state=states[0])


def test_wrist_camera_samples_point_at_the_named_object_where_the_camera_saw_it(demos):
    """The wrist pixel comes from forward kinematics of the recorded joint state: in the recorded wrist
    image it lands on the object the pick names (its color), and once the gripper has closed it is gone."""
    from hirobot_low.data import IMAGE_EVERY, ChunkSamples
    from hirobot_sim.catalog import COLORS
    from hirobot_sim.episodes import DemoDataset
    from hirobot_sim.scene import sample_layout

    PALE = {"white", "beige", "gray"}  # not told apart from the table by color
    ep = DemoDataset(demos).episode(0)
    cfg = FlowVLAConfig(**{**TINY, "cameras": ("front", "wrist"), "keypoint_camera": "front",
                           "wrist_keypoint_cameras": ("wrist",)})
    data = ChunkSamples([ep], cfg, {lab: torch.zeros(384) for lab in set(ep.labels)})
    layout = sample_layout("table_bussing", ep.seed)
    checked = 0
    for pick in (s for s in ep.segments if s["label"].startswith("pick up")):
        obj = next(o for o in layout.objects if pick["label"] == f"pick up the {o.color} {o.kind}")
        if obj.color in PALE:
            continue
        k = pick["start"] + (pick["end"] - pick["start"]) // 3    # approaching: the object in view, not yet held
        k -= k % IMAGE_EVERY
        sample = data[data.index.index((0, k))]
        assert sample["wrist_pixel"].shape == (1, 2) and sample["wrist_pixel_valid"].tolist() == [True]
        image = ep.images["wrist"][k // IMAGE_EVERY].astype(float) / 255.0
        x, y = ((sample["wrist_pixel"][0].numpy() + 1) / 2 * image.shape[0]).astype(int)
        seen = image[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2].reshape(-1, 3).mean(0)
        colors = {o.color for o in layout.objects} | {"white"}  # white: the table
        nearest = min(colors, key=lambda c: np.linalg.norm(np.asarray(COLORS[c]) - seen))
        assert nearest == obj.color, (pick["label"], seen)
        closed = next(j for j in range(pick["start"], pick["end"]) if ep.state[j, 6] > 0.5)
        assert data[data.index.index((0, closed))]["wrist_pixel_valid"].tolist() == [False]
        checked += 1
    assert checked >= 1


def test_flat_synthetic_samples_swap_the_command_for_user_words_that_lead_to_the_skill(demos):
    """The flat VLA with synthetic data: p_gen words in place of the command, only words under which
    the segment's own skill is what the oracle accepts."""
    import collections

    from hirobot_high.data import flat_words
    from hirobot_high.intent import acceptable_commands
    from hirobot_high.pgen import Generator
    from hirobot_low.data import ChunkSamples
    from hirobot_sim.episodes import DemoDataset

    ep = DemoDataset(demos).episode(0)
    segments = flat_words(ep, Generator(seed=0))
    assert len(segments) >= 3 and {s[:2] for s in segments} <= {(s["start"], s["end"]) for s in ep.segments}
    assert all(words for *_, words in segments)
    from hirobot_sim.scene import sample_layout

    # the same words again, now with their conversations: each segment's words come from one under which
    # its skill is acceptable (generic words such as "carry on" also turn up under other prompts, where
    # they lead elsewhere: the flat VLA sees only the latest words)
    generator = Generator(seed=0)
    layout, done = sample_layout(ep.domain, ep.seed), []
    for start, _, words in segments:
        label = ep.labels[start]
        leading = set()
        for _ in range(4):
            for ex in generator.moment_examples(layout, done):
                users = [t for who, t in ex.turns if who == "user"]
                if ex.response != "clarification" and label in acceptable_commands(layout, ex.intent, done):
                    leading.add(users[-1])
        assert set(words) <= leading, (label, set(words) - leading)
        done.append(label)

    cfg = FlowVLAConfig(**TINY, segment_start_boost=0)
    texts = {}
    data = ChunkSamples([ep], cfg, lambda t: texts.update({x: torch.randn(384) for x in t}) or texts,
                        words=lambda e: segments, words_share=0.5)
    assert set(data.text_table) >= {w for *_, ws in segments for w in ws} | set(ep.labels)
    start, end, words = segments[0]
    drawn = collections.Counter(data.command_text(0, start + 1) for _ in range(400))
    assert 150 < drawn[ep.labels[start]] < 250                      # half the label, half the words
    assert set(drawn) - {ep.labels[start]} <= set(words) and len(drawn) > 2
    plain = ChunkSamples([ep], cfg, texts)                          # without words: always the label
    assert all(plain.command_text(0, k) == ep.labels[k] for k in range(0, ep.num_steps, 7))


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def train(demos, out, steps, nproc=1, module="hirobot_low.train", extra=()):
    # one machine: rendezvous and gloo on loopback
    cmd = [sys.executable, "-m", "torch.distributed.run", f"--nproc-per-node={nproc}", "--master-addr=127.0.0.1",
           f"--master-port={free_port()}"] if nproc > 1 else [sys.executable]
    cmd += ["-m", module, *extra, "--domain", "table_bussing", "--demos", str(demos), "--out", str(out),
            "--steps", str(steps), "--batch-size", "4", "--log-every", "1", "--save-every", "2",
            "--threads", "1", "--config", json.dumps(TINY)]
    env = dict(os.environ, GLOO_SOCKET_IFNAME="lo")
    return subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)


def test_ddp_two_processes_train_and_resume(demos, tmp_path):
    out = tmp_path / "ckpt"
    result = train(demos, out, steps=2, nproc=2)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "2 process(es)" in result.stderr and "step 2/2" in result.stderr
    model, meta = load_policy(out)
    assert meta["step"] == 2 and meta["domain"] == "table_bussing" and meta["skills"]
    from hirobot_sim.episodes import DemoDataset
    first = DemoDataset(str(demos), domain="table_bussing").episode(0).state[0]
    assert np.allclose(meta["ready_state"], first, atol=1e-4)  # where the demos start: the runner's ready pose
    again = train(demos, out, steps=4)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resuming from step 2" in again.stderr and "step 4/4" in again.stderr
    log = (out / "train_log.csv").read_text().splitlines()
    # the auxiliary losses are logged beside the total
    assert log[0] == "step,loss,lr,seconds,keypoint_loss,target_loss,wrist_keypoint_loss" and len(log) == 5 and \
        (out / "loss.png").is_file()


def test_flat_vla_with_synthetic_data_trains_on_user_words(demos, tmp_path):
    result = train(demos, tmp_path / "flat", steps=2, module="hirobot_high.train_flat", extra=("--share", "0.5"))
    assert result.returncode == 0, result.stderr[-3000:]
    model, meta = load_policy(tmp_path / "flat")
    assert meta["synthetic_words_share"] == 0.5 and "go back to home position" in meta["skills"]
    assert not any("?" in s for s in meta["skills"])          # the skills, not the user's words
    bad = train(demos, tmp_path / "bad", steps=2, module="hirobot_high.train_flat", extra=("--share", "2"))
    assert bad.returncode == 2 and "--share must be in (0, 1]" in bad.stderr


def test_checkpoint_reloads_bit_exactly_and_broken_ones_fail_clearly(tmp_path):
    cfg = FlowVLAConfig(**TINY)
    model = FlowVLA(cfg).eval()
    save_checkpoint(model, tmp_path / "ok", meta={"domain": "table_bussing"})
    loaded, meta = load_policy(tmp_path / "ok")
    assert meta == {"domain": "table_bussing"}
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), loaded.state_dict().values()))
    with pytest.raises(CheckpointError, match="no low-level checkpoint"):
        load_policy(tmp_path / "missing")
    shutil.copytree(tmp_path / "ok", tmp_path / "mismatch")
    doc = json.loads((tmp_path / "mismatch" / "config.json").read_text())
    doc["config"]["expert_layers"] = 2
    (tmp_path / "mismatch" / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="does not match its config"):
        load_policy(tmp_path / "mismatch")
    shutil.copytree(tmp_path / "ok", tmp_path / "corrupt")
    (tmp_path / "corrupt" / "model.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_policy(tmp_path / "corrupt")
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    save_checkpoint(model, tmp_path / "nan")
    with pytest.raises(CheckpointError, match="NaN"):
        load_policy(tmp_path / "nan")


def test_init_from_another_domain_keeps_this_domains_normalization_and_matches_cameras_by_kind(tmp_path):
    from hirobot_low.train import init_from

    def model(cameras, dim, offset):
        m = FlowVLA(FlowVLAConfig(**TINY, cameras=cameras, state_dim=dim, action_dim=dim))
        m.set_normalization(state_mean=np.full(dim, offset), state_std=np.ones(dim),
                            action_mean=np.full(dim, offset), action_std=np.ones(dim))
        with torch.no_grad():
            m.image_encoder.camera_embedding.copy_(torch.arange(len(cameras)).view(-1, 1, 1) + offset)
        return m

    bussing = model(("front", "wrist"), 7, 10.0)
    save_checkpoint(bussing, tmp_path / "bussing", meta={"domain": "table_bussing"})
    sandwich = model(("base", "left_wrist", "right_wrist"), 14, 20.0)
    kept = init_from(sandwich, sandwich.cfg, tmp_path / "bussing", "sandwich")
    assert {"state_mean", "action_std", "action_mask"} <= set(kept)
    assert torch.equal(sandwich.state_mean, torch.full((14,), 20.0)) and int(sandwich.action_mask.sum()) == 14
    # fixed camera from the fixed one, both wrists from the wrist
    assert sandwich.image_encoder.camera_embedding.flatten(1)[:, 0].tolist() == [10.0, 11.0, 11.0]
    assert torch.equal(sandwich.state_proj.weight, bussing.state_proj.weight)
    again = model(("front", "wrist"), 7, 30.0)
    assert init_from(again, again.cfg, tmp_path / "bussing", "table_bussing") == []   # same domain: everything
    assert torch.equal(again.state_mean, torch.full((7,), 10.0))


def test_recovery_episodes_start_where_the_policy_left_the_robot(tmp_path):
    import numpy as np

    from hirobot_common.bag import BagReader
    from hirobot_low.policy import LowLevelRunner
    from hirobot_low.recovery import policy_prelude
    from hirobot_sim.episodes import DemoDataset, record_episode

    runner = LowLevelRunner(os.path.join(os.path.dirname(__file__), "..", "checkpoints", "low_table_bussing"))
    summary = record_episode("table_bussing", 5, tmp_path / "plain")
    recovered = record_episode("table_bussing", 5, tmp_path / "recovery",
                               prelude=policy_prelude(runner, np.random.default_rng(0), pick_share=1.0))
    note = json.loads(BagReader(tmp_path / "recovery" / "table_bussing_00005").custom_data()["prelude"])
    assert note["command"].startswith("pick up") and 0.3 <= note["policy_seconds"] <= 2.5
    plain, ep = DemoDataset(tmp_path / "plain").episode(0), DemoDataset(tmp_path / "recovery", successful_only=False).episode(0)
    # the recording starts at the state the policy left, on the command it was given, and is shorter
    assert ep.segments[0]["label"] == note["command"] and ep.labels[0] == note["command"]
    assert not np.allclose(ep.state[0], plain.state[0], atol=1e-3)
    assert recovered["steps"] < summary["steps"] or note["plan_step"] == 0
