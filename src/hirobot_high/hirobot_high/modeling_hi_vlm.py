"""The high-level policy: a small prefix-LM vision-language model.

Prefix (bidirectional): image tokens of the overview camera (with a grounding head, one more token: its
probabilities of what is still to be picked; with cfg.state_dim, one token of the robot's joint state),
then the conversation: each user turn as
its contextual all-MiniLM-L6-v2 token features (frozen, pretrained: the language knowledge), each robot
utterance and each issued command as one MiniLM sentence embedding, all tagged with their role and how
many turns ago they happened. Suffix (causal): the answer

    [CLS] command tokens [SEP] utterance tokens [SEP]

over a WordPiece sub-vocabulary of MiniLM (cfg.vocab), embedded with MiniLM's own word vectors, trained
with next-token cross-entropy. The command comes first so it reaches the low level before the
utterance is decoded, and its decoding is constrained to the skill vocabulary (a trie: see policy.py).

                 prefix  suffix
    prefix   [    1        0    ]
    suffix   [    1     causal  ]
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from hirobot_low.modeling_flow_vla import random_shift

from .configuration_hi_vlm import HiVLMConfig

CLS, SEP, PAD = 101, 102, 0
ROLES = {"user": 0, "robot": 1, "command": 2}


class ImageEncoder(nn.Module):
    """(B, 3, S, S) in [0, 1] -> tokens (B, G*G, D). Five convolutions (S/8 feature map, receptive field
    ~70 px at S=160: a whole object and its color) pooled to a G x G grid."""

    def __init__(self, cfg: HiVLMConfig):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 32, 5, stride=2, padding=2), nn.GELU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(64, 64, 3, padding=1), nn.GELU(),
            nn.Conv2d(64, 128, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(128, 128, 3, padding=1), nn.GELU(),
            nn.AdaptiveAvgPool2d(cfg.image_grid), nn.Conv2d(128, cfg.d_model, 1))
        self.position = nn.Parameter(torch.randn(1, cfg.image_grid ** 2, cfg.d_model) * 0.02)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(images * 2.0 - 1.0).flatten(2).transpose(1, 2) + self.position


class SceneHead(nn.Module):
    """Image tokens (B, T, D) -> (B, K) logits: is the object of each of cfg.scene_labels still to be
    picked. Each token says what it sees; an object is there if some token sees it: a soft max over
    tokens (log-sum-exp, gradient to all of them, minus log T). It reads the tokens the prefix gets, so
    what it is trained to see (vision_pretrain.py) is in the VLM's input."""

    def __init__(self, cfg: HiVLMConfig):
        super().__init__()
        self.proj = nn.Sequential(nn.LayerNorm(cfg.d_model), nn.Linear(cfg.d_model, len(cfg.scene_labels)))

    def evidence(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, T, D) -> (B, T, K) logits: what each token sees, so where in the image each object is."""
        return self.proj(tokens)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return torch.logsumexp(self.evidence(tokens), dim=1) - math.log(tokens.shape[1])


class Layer(nn.Module):
    """Pre-norm transformer layer whose attention takes a mask and returns its keys/values (the cache)."""

    def __init__(self, d: int, heads: int, ff_mult: int):
        super().__init__()
        self.heads = heads
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, ff_mult * d), nn.GELU(), nn.Linear(ff_mult * d, d))

    def forward(self, x, mask=None, past=None):
        """x (B, T, D); mask (B, 1, T, T_past + T) bool (True = may attend); past: (k, v) (B, h, T_past, D/h)."""
        b, t, d = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        if past is not None:
            k, v = torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        x = x + self.out(y.transpose(1, 2).reshape(b, t, d))
        return x + self.mlp(self.norm2(x)), (k, v)


class HiVLM(nn.Module):
    """Batches are dicts:
      images      (B, 3, S, S) float in [0, 1]     the overview camera
      ctx         (B, C, 384) float                 conversation features (MiniLM), padded
      ctx_role    (B, C) long                       0 user, 1 robot, 2 command
      ctx_age     (B, C) long                       turns ago (0 = the latest turn)
      ctx_pos     (B, C) long                       token position inside its turn
      ctx_mask    (B, C) bool                       real (not padding)
      suffix      (B, L) long                       answer token indices into cfg.vocab (training)
      suffix_mask (B, L) bool
      scene, scene_weight (B, K) float              optional grounding targets (see HiVLMConfig.scene_labels)
      state       (B, cfg.state_dim) float          optional joint state, zero-padded (HiVLMConfig.state_dim)
      state_mask  (B,) bool                         optional: False where the state is unknown
      image_tokens (tokens, raw) of see(images)     optional, inference: one frame encoded once for several
                                                    prefixes of it (images is then not read)
    """

    def __init__(self, cfg: HiVLMConfig, word_vectors: torch.Tensor | None = None):
        super().__init__()
        if not cfg.vocab:
            raise ValueError("HiVLMConfig.vocab is empty: build it from the training targets (train.py)")
        self.cfg = cfg
        d, v = cfg.d_model, len(cfg.vocab)
        self.image_encoder = ImageEncoder(cfg)
        self.ctx_proj = nn.Linear(cfg.text_dim, d)
        self.role = nn.Embedding(len(ROLES), d)
        self.age = nn.Embedding(cfg.max_turns + 1, d)
        self.ctx_position = nn.Embedding(cfg.user_tokens + cfg.user_sentence_token, d)  # the sentence token last
        self.segment = nn.Parameter(torch.randn(3, d) * 0.02)      # image / conversation / answer
        # MiniLM's word vectors of the sub-vocabulary: inputs and (tied) outputs of the decoder
        self.register_buffer("word_vectors", torch.zeros(v, cfg.text_dim) if word_vectors is None else word_vectors.clone())
        self.word_in = nn.Linear(cfg.text_dim, d)
        self.answer_position = nn.Embedding(cfg.max_command_tokens + cfg.max_utterance_tokens + 4, d)
        self.layers = nn.ModuleList(Layer(d, cfg.n_heads, cfg.ff_mult) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(d)
        self.word_out = nn.Linear(d, cfg.text_dim)
        self.out_bias = nn.Parameter(torch.zeros(v))
        self.register_buffer("vocab_ids", torch.tensor(cfg.vocab, dtype=torch.long))
        self.scene_head = SceneHead(cfg) if cfg.scene_labels else None
        self.scene_in = nn.Linear(len(cfg.scene_labels), d) if cfg.scene_labels else None
        self.state_in = nn.Sequential(nn.Linear(cfg.state_dim, d), nn.GELU(), nn.Linear(d, d)) if cfg.state_dim else None
        if cfg.freeze_vision:  # pretrained (vision_pretrain.py): keep what it learned to see
            self.image_encoder.requires_grad_(False)
            if self.scene_head is not None:
                self.scene_head.requires_grad_(False)

    # -- pieces --------------------------------------------------------------------------------
    def see(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, S, S) -> the prefix's image tokens (B, G*G, D), and the same before the segment tag (the grounding head's input)."""
        if self.training and self.cfg.augment_shift:  # the layouts are few: keep it from memorizing pixels
            images = random_shift(images[:, None], self.cfg.augment_shift)[:, 0]
        tokens = self.image_encoder(images)
        return tokens + self.segment[0], tokens

    def embed_prefix(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """-> tokens (B, P, D), mask (B, P) bool, the grounding head's logits (B, K) (None without a head)."""
        img, raw = batch["image_tokens"] if "image_tokens" in batch else self.see(batch["images"])
        scene = None
        if self.scene_head is not None:  # what the head sees, as one more image token
            scene = self.scene_logits(raw)
            img = torch.cat([img, self.scene_in(scene.sigmoid())[:, None] + self.segment[0]], dim=1)
        ctx = (self.ctx_proj(batch["ctx"]) + self.role(batch["ctx_role"])
               + self.age(batch["ctx_age"].clamp_max(self.cfg.max_turns))
               + self.ctx_position(batch["ctx_pos"].clamp_max(self.ctx_position.num_embeddings - 1)) + self.segment[1])
        seen = torch.ones(img.shape[:2], dtype=torch.bool, device=img.device)
        if self.training and self.cfg.image_dropout and self.scene_head is not None:
            hidden = torch.rand(img.shape[0], device=img.device) < self.cfg.image_dropout
            seen[:, :self.cfg.image_grid ** 2] &= ~hidden[:, None]
        tokens, masks = [img], [seen]
        if self.state_in is not None:
            b = img.shape[0]
            state = batch.get("state")
            if state is None:
                state, known = img.new_zeros(b, self.cfg.state_dim), torch.zeros(b, dtype=torch.bool, device=img.device)
            else:
                known = batch.get("state_mask", torch.ones(b, dtype=torch.bool, device=img.device))
            if self.training and self.cfg.state_dropout:
                known = known & (torch.rand(b, device=img.device) >= self.cfg.state_dropout)
            tokens.append(self.state_in(state)[:, None] + self.segment[0])
            masks.append(known[:, None])
        mask = torch.cat(masks + [batch["ctx_mask"]], dim=1)
        return torch.cat(tokens + [ctx], dim=1), mask, scene

    def embed_answer(self, tokens: torch.Tensor, start: int = 0) -> torch.Tensor:
        """tokens (B, L) indices into the sub-vocabulary -> (B, L, D)."""
        pos = torch.arange(start, start + tokens.shape[1], device=tokens.device)
        return self.word_in(self.word_vectors[tokens]) + self.answer_position(pos)[None] + self.segment[2]

    def logits(self, h: torch.Tensor) -> torch.Tensor:
        """(B, L, D) -> (B, L, V) over the sub-vocabulary."""
        return self.word_out(self.norm(h)) @ self.word_vectors.T + self.out_bias

    def scene_logits(self, image_tokens: torch.Tensor) -> torch.Tensor:
        """(B, T, D) raw image tokens -> (B, K): still to pick, per scene label (SceneHead)."""
        return self.scene_head(image_tokens)

    # -- training ------------------------------------------------------------------------------
    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """Next-token cross-entropy of the answer given the prefix."""
        prefix, pmask, scene_logits = self.embed_prefix(batch)
        answer = batch["suffix"]
        amask = batch["suffix_mask"]
        x = torch.cat([prefix, self.embed_answer(answer[:, :-1])], dim=1)
        p, s = prefix.shape[1], answer.shape[1] - 1
        causal = torch.ones(s, s, dtype=torch.bool, device=x.device).tril()
        mask = torch.zeros(x.shape[0], p + s, p + s, dtype=torch.bool, device=x.device)
        mask[:, :, :p] = pmask[:, None, :]
        mask[:, p:, p:] = causal
        mask[:, :p, p:] = False
        mask = mask[:, None]
        for layer in self.layers:
            x, _ = layer(x, mask)
        logits = self.logits(x[:, p:])
        target, valid = answer[:, 1:], amask[:, 1:]
        loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), target.reshape(-1), reduction="none")
        weight = valid.float()
        if self.cfg.command_loss_weight != 1.0:
            sep = target == self.cfg.vocab.index(SEP)
            part = sep.long().cumsum(1) - sep.long()  # 0: the first part (its [SEP] included), 1: the second
            command = part == (1 if self.cfg.utterance_first else 0)
            weight = weight * torch.where(command, self.cfg.command_loss_weight, 1.0)
        loss = (loss * weight.reshape(-1)).sum() / weight.sum().clamp_min(1)
        info = {"loss": float(loss.detach())}
        if scene_logits is not None and "scene" in batch:
            weight = batch["scene_weight"]
            scene = F.binary_cross_entropy_with_logits(scene_logits, batch["scene"], weight=weight,
                                                       reduction="sum")
            scene = scene / weight.sum().clamp_min(1)
            info["next_token_loss"], info["scene_loss"] = info["loss"], float(scene.detach())
            loss = loss + self.cfg.scene_loss_weight * scene
            info["loss"] = float(loss.detach())
        return loss, info

    # -- inference -----------------------------------------------------------------------------
    @torch.no_grad()
    def prefill(self, batch: dict, with_scene: bool = False):
        """Run the prefix once: (per-layer KV cache, prefix mask (B, P)), and with ``with_scene`` the
        grounding head's probabilities (B, K) (None without a head)."""
        x, pmask, scene = self.embed_prefix(batch)
        if scene is not None:
            scene = scene.sigmoid()
        mask = pmask[:, None, None, :].expand(-1, 1, x.shape[1], -1)
        cache = []
        for layer in self.layers:
            x, kv = layer(x, mask)
            cache.append(kv)
        return (cache, pmask, scene) if with_scene else (cache, pmask)

    @torch.no_grad()
    def step(self, token: torch.Tensor, position: int, cache: list, mask: torch.Tensor) -> tuple[torch.Tensor, list, torch.Tensor]:
        """One decoding step: token (B,) sub-vocab index at answer ``position`` -> (logits (B, V), cache, mask)."""
        x = self.embed_answer(token[:, None], position)
        mask = torch.cat([mask, torch.ones(mask.shape[0], 1, dtype=torch.bool, device=mask.device)], dim=1)
        new_cache = []
        for layer, past in zip(self.layers, cache):
            x, kv = layer(x, mask[:, None, None, :], past)
            new_cache.append(kv)
        return self.logits(x)[:, -1], new_cache, mask
