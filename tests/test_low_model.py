"""The low-level flow-matching VLA: shapes, padding masks, blockwise attention, learning, checkpoints."""

from __future__ import annotations

import pytest
import torch

from hirobot_low.configuration_flow_vla import FlowVLAConfig
from hirobot_low.modeling_flow_vla import FlowVLA

SMALL = dict(d_model=64, n_heads=4, prefix_layers=2, expert_layers=2, image_size=32, image_grid=2, horizon=8)


def batch(cfg: FlowVLAConfig, b: int = 3, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"images": torch.rand(b, len(cfg.cameras), 3, cfg.image_size, cfg.image_size, generator=g),
            "text": torch.randn(b, cfg.text_dim, generator=g),
            "state": torch.randn(b, cfg.state_dim, generator=g),
            "actions": torch.randn(b, cfg.horizon, cfg.action_dim, generator=g)}


@pytest.mark.parametrize("action_dim, state_dim, cameras", [(7, 7, ("shoulder", "wrist")),
                                                            (14, 14, ("base", "left_wrist", "right_wrist")),
                                                            (16, 17, ("base", "left_wrist", "right_wrist"))])
def test_chunk_shapes_for_every_embodiment(action_dim, state_dim, cameras):
    cfg = FlowVLAConfig(action_dim=action_dim, state_dim=state_dim, cameras=cameras, **SMALL)
    model = FlowVLA(cfg).eval()
    chunk = model.predict_action_chunk(batch(cfg))
    assert chunk.shape == (3, cfg.horizon, action_dim) and torch.isfinite(chunk).all()


def test_padded_action_dims_are_masked_out():
    cfg = FlowVLAConfig(**SMALL)
    model = FlowVLA(cfg)
    cache = model.encode_prefix(batch(cfg))
    v = model.velocity(torch.randn(3, cfg.horizon, cfg.max_action_dim), torch.rand(3), cache)
    assert torch.all(v[..., cfg.action_dim:] == 0) and v[..., : cfg.action_dim].abs().sum() > 0


def test_prefix_does_not_see_actions_and_actions_see_the_prefix():
    cfg = FlowVLAConfig(**SMALL)
    model = FlowVLA(cfg).eval()
    b = batch(cfg)
    cache = model.encode_prefix(b)
    x = torch.randn(3, cfg.horizon, cfg.max_action_dim)
    t = torch.full((3,), 0.5)
    base = model.velocity(x, t, cache)
    # changing the noisy actions leaves the prefix cache untouched (it is computed without them) ...
    again = model.encode_prefix(b)
    assert all(torch.equal(k1, k2) and torch.equal(v1, v2) for (k1, v1), (k2, v2) in zip(cache.kv, again.kv))
    # ... while changing the observation changes the predicted velocity, and so does one action token
    other = dict(b, text=torch.randn(3, cfg.text_dim))
    assert not torch.allclose(model.velocity(x, t, model.encode_prefix(other)), base)
    x2 = x.clone()
    x2[:, 0] += 1.0
    moved = model.velocity(x2, t, cache)
    assert not torch.allclose(moved[:, -1], base[:, -1])  # action tokens attend to each other


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="action_dim 20"):
        FlowVLAConfig(action_dim=20)
    with pytest.raises(ValueError, match="divisible"):
        FlowVLAConfig(d_model=30, n_heads=4)
    with pytest.raises(ValueError, match="unknown config field"):
        FlowVLAConfig.from_dict({"not_a_field": 1})


def test_flow_matching_loss_decreases_on_a_tiny_overfit_set():
    torch.manual_seed(0)
    cfg = FlowVLAConfig(**SMALL)
    model = FlowVLA(cfg)
    data = batch(cfg, b=4)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, betas=(0.9, 0.95), weight_decay=0.0)
    losses = []
    for _ in range(150):
        loss, _ = model(data)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.5 * first, (first, last)


def test_teacher_forcing_conditions_training_on_the_true_goal_and_inference_on_the_head():
    """With goal_teacher_forcing, a training sample with a known target conditions the expert on the
    true point (noised by goal_noise_m), one without on the head's estimate; at inference the head's
    estimate always, so a policy never needs the simulator's answer to act."""
    cfg = FlowVLAConfig(**{**SMALL, "goal_teacher_forcing": 1.0, "goal_noise_m": 0.0})
    model = FlowVLA(cfg)
    torch.nn.init.normal_(model.goal_proj.weight)  # zero-initialised: the goal would vanish
    data = dict(batch(cfg), target_xyz=torch.tensor([[0.5, 0.1, 0.2], [0.4, -0.2, 0.3], [0.0, 0.0, 0.0]]),
                target_valid=torch.tensor([True, True, False]))
    _, _, _, where = model.encode_prefix(data, with_tokens=True)
    cache = model.encode_prefix(data)
    assert torch.allclose(cache.goal[:2], model.goal_proj(data["target_xyz"][:2] * 10.0))
    assert torch.allclose(cache.goal[2], model.goal_proj(where[2]))
    noisy = FlowVLA(FlowVLAConfig(**{**SMALL, "goal_teacher_forcing": 1.0, "goal_noise_m": 0.03}))
    noisy.load_state_dict(model.state_dict())
    gap = noisy.encode_prefix(data).goal[:2] - cache.goal[:2]
    assert gap.abs().max() > 0  # noised, by a few cm
    model.eval()
    assert torch.allclose(model.encode_prefix(data).goal, model.goal_proj(where))
    with pytest.raises(ValueError, match="goal_teacher_forcing"):
        FlowVLAConfig(goal_teacher_forcing=1.5)


def test_guided_sampling_keeps_the_mode_of_the_chunk_under_way():
    """One observation, two demonstrated chunks (all +1 or all -1: go left or go right). Fresh samples
    take either; started from the rest of a +1 chunk, every sample stays +1, in half the steps."""
    torch.manual_seed(0)
    cfg = FlowVLAConfig(**{**SMALL, "relative_action_dims": ()})
    model = FlowVLA(cfg)
    obs = batch(cfg, b=1)
    obs = {k: v.expand(32, *v.shape[1:]).clone() for k, v in obs.items()}
    sign = torch.where(torch.arange(32) % 2 == 0, 1.0, -1.0)
    obs["actions"] = sign[:, None, None].expand(32, cfg.horizon, cfg.action_dim).clone()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, betas=(0.9, 0.95), weight_decay=0.0)
    for _ in range(200):
        loss, _ = model(obs)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    calls = []
    model.velocity = lambda *a, real=model.velocity: calls.append(1) or real(*a)
    fresh = model.predict_action_chunk(obs).mean((1, 2))
    assert (fresh > 0.5).sum() >= 4 and (fresh < -0.5).sum() >= 4, fresh  # both modes
    calls.clear()
    guide = torch.ones(32, cfg.horizon, cfg.action_dim)
    guided = model.predict_action_chunk(obs, guide=guide, guide_time=0.5).mean((1, 2))
    assert (guided > 0.5).all(), guided
    assert len(calls) == cfg.num_steps // 2


def test_keypoint_loss_teaches_the_map_to_find_the_named_spot():
    """Two commands, two target pixels on the same image: after training on the keypoint loss alone,
    the supervised map's expected position follows the command (what FiLM + the loss are for)."""
    from hirobot_low.modeling_flow_vla import heatmap_cross_entropy

    torch.manual_seed(0)
    cfg = FlowVLAConfig(keypoint_camera="shoulder", keypoints=2, **{**SMALL, "image_size": 64})
    model = FlowVLA(cfg)
    b = batch(cfg, b=2)
    b["images"] = b["images"][:1].expand(2, -1, -1, -1, -1).clone()
    pixel = torch.tensor([[-0.5, 0.5], [0.6, -0.4]])
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for _ in range(150):
        _, _, logits, _ = model.encode_prefix(b, with_tokens=True)
        loss = heatmap_cross_entropy(logits[:, 0, 0], pixel).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    attn = logits[:, 0, 0].detach().flatten(1).softmax(-1).view(2, 8, 8)
    cells = (torch.arange(8.0) + 0.5) / 8 * 2 - 1                  # cell centers in image units
    found = torch.stack([(attn.sum(1) * cells).sum(-1), (attn.sum(2) * cells).sum(-1)], dim=-1)
    assert (found - pixel).abs().max() < 0.15, found
    # the loss is lowest at the target and the full forward pass reports it
    assert heatmap_cross_entropy(logits[:1, 0, 0].detach(), pixel[:1]) < heatmap_cross_entropy(logits[:1, 0, 0].detach(), pixel[1:])
    _, info = model(dict(b, target_pixel=pixel, target_pixel_valid=torch.tensor([True, False])))
    assert "keypoint_loss" in info


def test_normalization_round_trips_and_travels_with_the_weights(tmp_path):
    cfg = FlowVLAConfig(**SMALL)
    model = FlowVLA(cfg)
    model.set_normalization(torch.arange(7.0), torch.full((7,), 2.0), torch.arange(7.0) * 0.1, torch.full((7,), 0.5))
    a = torch.randn(2, cfg.horizon, 7)
    assert torch.allclose(model.unnormalize_actions(model.normalize_actions(a)), a, atol=1e-6)
    torch.save(model.state_dict(), tmp_path / "m.pt")
    again = FlowVLA(FlowVLAConfig.from_dict(cfg.to_dict()))
    again.load_state_dict(torch.load(tmp_path / "m.pt"))
    noise = torch.randn(3, cfg.horizon, cfg.max_action_dim)
    b = batch(cfg)
    assert torch.equal(model.eval().predict_action_chunk(b, noise), again.eval().predict_action_chunk(b, noise))


def test_relative_action_dims_are_offsets_from_the_state():
    cfg = FlowVLAConfig(relative_action_dims=(0, 1, 2, 3, 4, 5), **SMALL)
    model = FlowVLA(cfg).eval()
    b = batch(cfg)
    rel = model.to_relative(b["actions"], b["state"])
    assert torch.allclose(rel[..., :6], b["actions"][..., :6] - b["state"][:, None, :6])
    assert torch.equal(rel[..., 6], b["actions"][..., 6])          # the gripper stays absolute
    assert torch.allclose(model.from_relative(rel, b["state"]), b["actions"], atol=1e-6)
    # the sampled chunk follows the state: the same relative prediction lands around a moved arm
    noise = torch.randn(3, cfg.horizon, cfg.max_action_dim)
    moved = dict(b, state=b["state"] + 0.0)
    moved["state"][:, :6] += 1.0
    model.state_proj.weight.data.zero_()                            # make the prediction ignore the state ...
    shift = model.predict_action_chunk(moved, noise) - model.predict_action_chunk(b, noise)
    assert torch.allclose(shift[..., :6], torch.ones_like(shift[..., :6]), atol=1e-4)  # ... then it moves with it
    assert torch.allclose(shift[..., 6], torch.zeros_like(shift[..., 6]), atol=1e-4)
    with pytest.raises(ValueError, match="relative_action_dims"):
        FlowVLAConfig(relative_action_dims=(9,))


def test_sentence_encoder_loads_shipped_weights_and_knows_paraphrases():
    from hirobot_low.text_encoder import shared_encoder

    enc = shared_encoder()
    v = enc(["pick up the cup", "grab the plastic cup", "go to the shelf",
             "A man is eating food.", "A man is eating a piece of bread."])
    assert v.shape == (5, 384) and torch.allclose(v.norm(dim=-1), torch.ones(5), atol=1e-5)
    sim = v @ v.T
    assert sim[0, 1] > sim[0, 2] + 0.2             # a paraphrase is closer than another skill
    assert abs(sim[3, 4].item() - 0.755) < 0.03     # the published all-MiniLM-L6-v2 similarity of this pair


def test_loading_the_sentence_encoder_leaves_the_callers_random_stream_where_it_was():
    """Built lazily at an evaluation's first command, after the episode seeded the flow's noise: its
    layers' throwaway init must not shift that noise (a first episode then differed from its rerun)."""
    from hirobot_low.text_encoder import SentenceEncoder

    torch.manual_seed(7)
    expected = torch.randn(4)
    torch.manual_seed(7)
    SentenceEncoder()
    assert torch.equal(torch.randn(4), expected)


def test_a_heading_enters_the_state_as_cos_sin_so_a_full_turn_changes_nothing():
    mobile = dict(SMALL, action_dim=16, state_dim=17, cameras=("base", "left_wrist", "right_wrist"))
    noise = torch.randn(3, SMALL["horizon"], 16)
    turned = lambda b, by: dict(b, state=torch.cat([b["state"][:, :16], b["state"][:, 16:] + by], dim=1))
    cfg = FlowVLAConfig(heading_state_dims=(16,), **mobile)
    model = FlowVLA(cfg).eval()
    b = batch(cfg)
    chunk = model.predict_action_chunk(b, noise)
    assert torch.allclose(model.predict_action_chunk(turned(b, 2 * torch.pi), noise), chunk, atol=1e-4)
    assert not torch.allclose(model.predict_action_chunk(turned(b, 0.5), noise), chunk, atol=1e-3)  # still seen
    # the raw angle, as before: a full turn is another state
    plain = FlowVLA(FlowVLAConfig(**mobile)).eval()
    assert not torch.allclose(plain.predict_action_chunk(turned(b, 2 * torch.pi), noise),
                              plain.predict_action_chunk(b, noise), atol=1e-3)
    with pytest.raises(ValueError, match="heading_state_dims"):
        FlowVLAConfig(heading_state_dims=(17,), **mobile)
