"""A pi0-style flow-matching VLA, small enough to run a chunk in tens of ms on one CPU core.

Prefix (bidirectional): image tokens of every camera, command tokens (from a sentence embedding),
one state token. Suffix: H action tokens, processed by an action expert whose every layer attends to
the prefix (keys/values computed once per chunk: the KV cache) and to all action tokens. The prefix
never attends to actions, so the attention mask is pi0's blockwise one:

                 prefix  actions
    prefix   [    1        0    ]
    actions  [    1        1    ]

The expert predicts the flow-matching velocity v(x_tau, tau) that carries noise (tau=1) to actions
(tau=0); sampling integrates it with ``num_steps`` Euler steps. Actions and state are normalized with
statistics stored in the weights (buffers), and padded to max dims with masks (7/14/16-D robots).
Arm-joint actions can be predicted relative to the current joint state (``relative_action_dims``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from .configuration_flow_vla import FlowVLAConfig


def sinusoidal(t: torch.Tensor, dim: int) -> torch.Tensor:
    """(B,) in [0, 1] -> (B, dim) embedding of the flow time."""
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    angles = t[:, None].float() * 1000.0 * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ImageEncoder(nn.Module):
    """(B, N_cam, 3, S, S) images in [0, 1] + (B, D) command features -> (B, N_cam * (G*G + K), D) tokens.

    One conv net shared by the cameras, FiLM-modulated by the command after each conv (as in RT-1), so
    what it extracts depends on which object is asked for. Per camera: G x G average-pooled tokens and
    K spatial-softmax keypoint tokens (expected feature position on the S/8 x S/8 map)."""

    def __init__(self, cfg: FlowVLAConfig):
        super().__init__()
        d, g, k = cfg.d_model, cfg.image_grid, cfg.keypoints
        widths = (32, 64, 128)
        self.convs = nn.ModuleList([nn.Conv2d(3, 32, 5, stride=2, padding=2), nn.Conv2d(32, 64, 3, stride=2, padding=1),
                                    nn.Conv2d(64, 128, 3, stride=2, padding=1)])
        self.film = nn.Linear(d, 2 * sum(widths))
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)  # starts as the identity modulation
        self.widths = widths
        self.pool = nn.AdaptiveAvgPool2d(g)
        self.grid_proj = nn.Conv2d(128, d, 1)
        self.keypoint_logits = nn.Conv2d(128, k, 1) if k else None
        self.keypoint_proj = nn.Linear(2, d)
        self.keypoint_embedding = nn.Parameter(torch.randn(1, k, d) * 0.02)
        self.camera_embedding = nn.Parameter(torch.zeros(len(cfg.cameras), 1, d))
        self.grid_embedding = nn.Parameter(torch.randn(1, g * g, d) * 0.02)

    def forward(self, images: torch.Tensor, command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """-> tokens, and the keypoint logits (B, N_cam, K, S/8, S/8) (None without keypoints)."""
        b, n = images.shape[:2]
        x = images.flatten(0, 1) * 2.0 - 1.0                        # (B*N, 3, S, S)
        film = self.film(command).repeat_interleave(n, dim=0)       # (B*N, 2 * sum(widths))
        offset = 0
        for conv, w in zip(self.convs, self.widths):
            gamma, beta = film[:, offset:offset + w], film[:, offset + w:offset + 2 * w]
            offset += 2 * w
            x = F.gelu(conv(x) * (1 + gamma[..., None, None]) + beta[..., None, None])
        tokens = self.grid_proj(self.pool(x)).flatten(2).transpose(1, 2) + self.grid_embedding  # (B*N, G*G, D)
        logits = None
        if self.keypoint_logits is not None:
            logits = self.keypoint_logits(x)                        # (B*N, K, h, w)
            h, w = logits.shape[-2:]
            attn = logits.flatten(2).softmax(-1).view_as(logits)
            ys = torch.linspace(-1, 1, h, device=x.device)
            xs = torch.linspace(-1, 1, w, device=x.device)
            kp = torch.stack([(attn.sum(2) * xs).sum(-1), (attn.sum(3) * ys).sum(-1)], dim=-1)  # (B*N, K, 2)
            tokens = torch.cat([tokens, self.keypoint_proj(kp) + self.keypoint_embedding], dim=1)
            logits = logits.view(b, n, *logits.shape[1:])
        tokens = tokens.view(b, n, -1, tokens.shape[-1]) + self.camera_embedding
        return tokens.flatten(1, 2), logits                          # (B, N*(G*G+K), D)


def heatmap_cross_entropy(logits: torch.Tensor, pixel: torch.Tensor, sigma: float = 0.7) -> torch.Tensor:
    """Logits (B, h, w) over a feature map, image point (B, 2) as (x, y) in [-1, 1] -> (B,) cross-entropy
    against a Gaussian of ``sigma`` cells at the point: the map's softmax learns to peak there, with
    sub-cell precision in its expected position."""
    b, h, w = logits.shape
    col = (pixel[:, 0] + 1) * w / 2 - 0.5                          # continuous cell index
    row = (pixel[:, 1] + 1) * h / 2 - 0.5
    rows = torch.arange(h, device=logits.device, dtype=torch.float32)
    cols = torch.arange(w, device=logits.device, dtype=torch.float32)
    d2 = (rows[None, :, None] - row[:, None, None]) ** 2 + (cols[None, None, :] - col[:, None, None]) ** 2
    target = torch.softmax(-d2.flatten(1) / (2 * sigma**2), dim=-1)
    return -(target * logits.flatten(1).log_softmax(-1)).sum(-1)


def random_shift(images: torch.Tensor, pad: int) -> torch.Tensor:
    """(B, N, 3, H, W) -> the same, each image shifted by up to ``pad`` pixels (edge-padded): DrQ's augmentation."""
    b, n, c, h, w = images.shape
    x = F.pad(images.flatten(0, 1), (pad,) * 4, mode="replicate")
    dx, dy = torch.randint(0, 2 * pad + 1, (2, b * n)).tolist()
    out = torch.stack([x[i, :, dy[i]:dy[i] + h, dx[i]:dx[i] + w] for i in range(b * n)])
    return out.view(b, n, c, h, w)


class PrefixCache(NamedTuple):
    """What the action expert needs from the prefix, computed once per chunk."""
    kv: list                  # per expert layer: keys, values (B, h, P, D/h) over the prefix tokens
    goal: torch.Tensor        # (B, D) conditioning from where the command's target is predicted to be


class Attention(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, d)

    def split(self, x: torch.Tensor) -> torch.Tensor:             # (B, T, D) -> (B, h, T, D/h)
        b, t, d = x.shape
        return x.view(b, t, self.heads, d // self.heads).transpose(1, 2)

    def keys_values(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        k, v = self.kv(x).chunk(2, dim=-1)
        return self.split(k), self.split(v)

    def forward(self, x: torch.Tensor, extra_kv: tuple | None = None) -> torch.Tensor:
        """x (B, T, D) attends to itself and, if given, to extra keys/values (B, h, P, D/h) first."""
        q = self.split(self.q(x))
        k, v = self.keys_values(x)
        if extra_kv is not None:
            k, v = torch.cat([extra_kv[0], k], dim=2), torch.cat([extra_kv[1], v], dim=2)
        y = F.scaled_dot_product_attention(q, k, v)               # (B, h, T, D/h): no mask needed, see module doc
        return self.out(y.transpose(1, 2).flatten(2))


class Block(nn.Module):
    """Pre-norm transformer block; with ``extra_kv`` the queries also see the prefix."""

    def __init__(self, d: int, heads: int, ff_mult: int):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = Attention(d, heads)
        self.mlp = nn.Sequential(nn.Linear(d, ff_mult * d), nn.GELU(), nn.Linear(ff_mult * d, d))

    def forward(self, x: torch.Tensor, extra_kv: tuple | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), extra_kv)
        return x + self.mlp(self.norm2(x))


class FlowVLA(nn.Module):
    """The low-level policy. Batches are dicts:
      images     (B, N_cam, 3, S, S) float in [0, 1]
      text       (B, text_dim)       sentence embedding of the command
      state      (B, state_dim)      joint state (raw units)
      actions    (B, H, action_dim)  target chunk (raw units), training only
      action_valid (B, H) bool       False for steps past the episode end, training only
    and, for the auxiliary losses (training only): target_xyz (B, 3) / target_valid (B,), target_pixel
    (B, 2) / target_pixel_valid (B,) in the keypoint camera, wrist_pixel (B, N_wrist, 2) /
    wrist_pixel_valid (B, N_wrist) in the wrist keypoint cameras; pixels as (x, y) in [-1, 1].
    """

    def __init__(self, cfg: FlowVLAConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.image_encoder = ImageEncoder(cfg)
        self.text_proj = nn.Linear(cfg.text_dim, cfg.text_tokens * d)
        self.state_proj = nn.Linear(2 * cfg.max_state_dim, d)       # values and their mask
        self.heading = list(cfg.heading_state_dims)
        if self.heading:                                            # their (cos, sin), in place of the value
            self.heading_proj = nn.Linear(2 * len(self.heading), d)
        self.prefix_type = nn.Parameter(torch.randn(3, d) * 0.02)  # image / text / state token types
        self.prefix = nn.ModuleList(Block(d, cfg.n_heads, cfg.ff_mult) for _ in range(cfg.prefix_layers))
        self.prefix_norm = nn.LayerNorm(d)
        self.action_in = nn.Linear(cfg.max_action_dim, d)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, d))
        self.action_pos = nn.Parameter(torch.randn(1, cfg.horizon, d) * 0.02)
        self.expert = nn.ModuleList(Block(d, cfg.n_heads, cfg.ff_mult) for _ in range(cfg.expert_layers))
        self.action_out = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, cfg.max_action_dim))
        self.target_head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 3))  # where the command points
        self.goal_proj = nn.Linear(3, d)
        nn.init.zeros_(self.goal_proj.weight)  # a model warm-started without it begins unchanged
        nn.init.zeros_(self.goal_proj.bias)
        # normalization statistics travel with the weights
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))
        self.register_buffer("action_mean", torch.zeros(cfg.action_dim))
        self.register_buffer("action_std", torch.ones(cfg.action_dim))
        mask = torch.zeros(cfg.max_action_dim, dtype=torch.bool)
        mask[: cfg.action_dim] = True
        self.register_buffer("action_mask", mask)                   # (A_max,) real action dims
        self.relative = list(cfg.relative_action_dims)

    # -- normalization -------------------------------------------------------------------------
    def set_normalization(self, state_mean, state_std, action_mean, action_std) -> None:
        for name, value in (("state_mean", state_mean), ("state_std", state_std),
                            ("action_mean", action_mean), ("action_std", action_std)):
            value = torch.as_tensor(value, dtype=torch.float32)
            if name.endswith("std"):
                value = value.clamp_min(1e-3)
            getattr(self, name).copy_(value)

    def _pad(self, x: torch.Tensor, size: int) -> torch.Tensor:
        return F.pad(x, (0, size - x.shape[-1]))

    def to_relative(self, actions: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """(B, H, action_dim) raw actions -> the same with ``relative_action_dims`` minus the state (B, S)."""
        if not self.relative:
            return actions
        out = actions.clone()
        out[..., self.relative] -= state[:, None, self.relative]
        return out

    def from_relative(self, actions: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        if not self.relative:
            return actions
        out = actions.clone()
        out[..., self.relative] += state[:, None, self.relative]
        return out

    def normalize_actions(self, a: torch.Tensor) -> torch.Tensor:   # (..., action_dim) -> (..., A_max), relative a
        return self._pad((a - self.action_mean) / self.action_std, self.cfg.max_action_dim)

    def unnormalize_actions(self, a: torch.Tensor) -> torch.Tensor:  # (..., A_max) -> (..., action_dim), relative a
        return a[..., : self.cfg.action_dim] * self.action_std + self.action_mean

    # -- prefix --------------------------------------------------------------------------------
    def encode_prefix(self, batch: dict, with_tokens: bool = False):
        """Run the prefix once; returns each expert layer's keys/values over it (the KV cache), and
        with ``with_tokens`` also the prefix outputs (B, P, D) and the keypoint logits."""
        b = batch["state"].shape[0]
        txt = self.text_proj(batch["text"]).view(b, self.cfg.text_tokens, -1)
        images = batch["images"]
        if self.training and self.cfg.augment_shift:
            images = random_shift(images, self.cfg.augment_shift)
        img, keypoint_logits = self.image_encoder(images, txt.mean(1))
        img = img + self.prefix_type[0]
        txt = txt + self.prefix_type[1]
        st = self.state_token(batch["state"])
        x = torch.cat([img, txt, (st + self.prefix_type[2])[:, None]], dim=1)  # (B, P, D)
        for block in self.prefix:
            x = block(x)
        x = self.prefix_norm(x)
        n_img = x.shape[1] - self.cfg.text_tokens - 1
        where = self.target_head(x[:, n_img:n_img + self.cfg.text_tokens].mean(1))  # (B, 3), in 0.1 m
        # detached: the target head stays a plain position estimate, trained by the target loss alone
        goal = self.goal_proj(self.goal_point(batch, where.detach())) if self.cfg.goal_conditioning \
            else torch.zeros_like(x[:, 0])
        cache = PrefixCache([blk.attn.keys_values(blk.norm1(x)) for blk in self.expert], goal)
        return (cache, x, keypoint_logits, where) if with_tokens else cache

    def goal_point(self, batch: dict, where: torch.Tensor) -> torch.Tensor:
        """(B, 3) point the expert is conditioned on, in 0.1 m: the target head's estimate ``where``; the
        batch's ``goal_xyz`` (B, 3) in m where given (a diagnostic: the arms fed the true point); in
        training, for ``goal_teacher_forcing`` of the samples with a known target, the true point
        noised (FlowVLAConfig)."""
        if "goal_xyz" in batch:
            return batch["goal_xyz"] * 10.0
        if not (self.training and self.cfg.goal_teacher_forcing and "target_xyz" in batch):
            return where
        forced = batch["target_valid"].bool() & (torch.rand(where.shape[0], device=where.device)
                                                 < self.cfg.goal_teacher_forcing)
        true = (batch["target_xyz"] + self.cfg.goal_noise_m * torch.randn_like(where)) * 10.0
        return torch.where(forced[:, None], true, where)

    def state_token(self, raw: torch.Tensor) -> torch.Tensor:
        """(B, state_dim) raw joint state -> (B, D): normalized values and their mask; headings enter as
        (cos, sin) through their own projection, their slots left empty."""
        state = (raw - self.state_mean) / self.state_std
        state_mask = torch.ones_like(state)
        if self.heading:
            state, state_mask = state.clone(), state_mask.clone()
            state[:, self.heading] = 0.0
            state_mask[:, self.heading] = 0.0
        st = self.state_proj(torch.cat([self._pad(state, self.cfg.max_state_dim),
                                        self._pad(state_mask, self.cfg.max_state_dim)], dim=-1))
        if self.heading:
            angle = raw[:, self.heading]
            st = st + self.heading_proj(torch.cat([angle.cos(), angle.sin()], dim=-1))
        return st

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, cache: PrefixCache) -> torch.Tensor:
        """x_t (B, H, A_max) noisy normalized actions, t (B,) -> predicted velocity (B, H, A_max)."""
        h = self.action_in(x_t) + self.action_pos[:, : x_t.shape[1]]
        h = h + (self.time_mlp(sinusoidal(t, self.cfg.d_model)) + cache.goal)[:, None]
        for block, kv in zip(self.expert, cache.kv):
            h = block(h, extra_kv=kv)
        return self.action_out(h) * self.action_mask

    # -- policy API ----------------------------------------------------------------------------
    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """Flow-matching loss on a batch: (loss, {"loss": float})."""
        a = self.normalize_actions(self.to_relative(batch["actions"], batch["state"]))  # (B, H, A_max)
        b = a.shape[0]
        noise = torch.randn_like(a)
        # pi0 samples the flow time from a Beta leaning toward noise, kept inside (0.001, 1)
        t = torch.distributions.Beta(1.5, 1.0).sample((b,)).to(a.device) * 0.999 + 0.001
        x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * a
        target = noise - a
        cache, _, keypoint_logits, where = self.encode_prefix(batch, with_tokens=True)
        pred = self.velocity(x_t, t, cache)
        valid = batch.get("action_valid", torch.ones(a.shape[:2], dtype=torch.bool, device=a.device))
        weight = valid[..., None].float() * self.action_mask.float()  # (B, H, A_max)
        loss = ((pred - target) ** 2 * weight).sum() / weight.sum().clamp_min(1.0)
        info = {"loss": float(loss.detach())}
        if "target_xyz" in batch and self.cfg.target_loss_weight:
            ok = batch["target_valid"].float()
            aux = (((where - batch["target_xyz"] * 10.0) ** 2).sum(-1) * ok).sum() / ok.sum().clamp_min(1.0)
            info["target_loss"] = float(aux.detach())
            loss = loss + self.cfg.target_loss_weight * aux
        if "target_pixel" in batch and self.cfg.keypoint_camera and self.cfg.keypoint_loss_weight:
            logits = keypoint_logits[:, self.cfg.cameras.index(self.cfg.keypoint_camera), 0]  # (B, h, w)
            ce = heatmap_cross_entropy(logits, batch["target_pixel"])
            ok = batch["target_pixel_valid"].float()
            kp_loss = (ce * ok).sum() / ok.sum().clamp_min(1.0)
            info["keypoint_loss"] = float(kp_loss.detach())
            loss = loss + self.cfg.keypoint_loss_weight * kp_loss
        if "wrist_pixel" in batch and self.cfg.wrist_keypoint_cameras and self.cfg.keypoint_loss_weight:
            cams = [self.cfg.cameras.index(c) for c in self.cfg.wrist_keypoint_cameras]
            logits = keypoint_logits[:, cams, 0].flatten(0, 1)       # (B * N_wrist, h, w)
            ce = heatmap_cross_entropy(logits, batch["wrist_pixel"].flatten(0, 1))
            ok = batch["wrist_pixel_valid"].flatten().float()
            wrist_loss = (ce * ok).sum() / ok.sum().clamp_min(1.0)
            info["wrist_keypoint_loss"] = float(wrist_loss.detach())
            loss = loss + self.cfg.keypoint_loss_weight * wrist_loss
        return loss, info

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict, noise: torch.Tensor | None = None, guide: torch.Tensor | None = None,
                             guide_time: float = 0.5) -> torch.Tensor:
        """Sample a chunk: (B, H, action_dim) in raw units. Prefix computed once, then Euler steps.

        ``guide`` (B, H, action_dim) raw actions, the rest of the chunk being executed (padded to H):
        the flow then starts at time ``guide_time`` from it, noised to that time, instead of at 1 from
        pure noise (and takes that share of the steps). A fresh sample every replan can land in another
        mode of the demos (descend now / adjust first), and alternating modes dither; started near the
        plan under way, the chunk keeps its mode and corrects it from the new observation."""
        b = batch["state"].shape[0]
        cache = self.encode_prefix(batch)
        x = noise if noise is not None else torch.randn(b, self.cfg.horizon, self.cfg.max_action_dim)
        x = x * self.action_mask
        start, steps = 1.0, self.cfg.num_steps
        if guide is not None:
            steps = max(1, round(guide_time * self.cfg.num_steps))
            start = steps / self.cfg.num_steps
            a = self.normalize_actions(self.to_relative(guide, batch["state"])) * self.action_mask
            x = start * x + (1 - start) * a
        dt = -start / steps
        for i in range(steps):
            t = torch.full((b,), start + i * dt)
            x = x + dt * self.velocity(x, t, cache)
        return self.from_relative(self.unnormalize_actions(x), batch["state"])

    def reset(self) -> None:
        """No recurrent state: chunks depend only on the current observation."""
