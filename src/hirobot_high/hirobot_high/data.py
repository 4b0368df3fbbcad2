"""High-level training data: p_gen conversations at real demo frames, encoded for the VLM.

``moments(episode)`` yields the frames where the high level decides (inside each skill segment, away
from its boundaries) with the commands carried out before; ``build_examples`` writes conversations
there; ``Conversations`` turns examples into tensors (conversation features from the frozen MiniLM,
cached per distinct text; answer tokens in the sub-vocabulary).
"""

from __future__ import annotations

import functools
import random
import re

import numpy as np
import torch

from hirobot_sim.episodes import Episode
from hirobot_sim.expert import plan, pose_at
from hirobot_sim.scene import gripper_dims, sample_layout
from hirobot_sim.tasks import TASKS, make_task

from .configuration_hi_vlm import OVERVIEW_CAMERA, HiVLMConfig
from .intent import HOME
from .modeling_hi_vlm import CLS, PAD, ROLES, SEP
from .pgen import FAILED_ATTEMPT_SHARE, SCENARIOS, Example, Generator, failed_attempt

MARGIN_STEPS = 10  # frames this close (0.2 s) to a skill boundary are ambiguous: not used


@functools.lru_cache(maxsize=1)
def encoder():
    from hirobot_low.text_encoder import shared_encoder
    return shared_encoder()


_USER_FEATURES: dict = {}
_SENTENCE_FEATURES: dict = {}


def user_features(text: str, max_tokens: int) -> torch.Tensor:
    """(T, 384) contextual MiniLM features of a user turn ([CLS] words [SEP], at most max_tokens)."""
    key = (text, max_tokens)
    if key not in _USER_FEATURES:
        _USER_FEATURES[key] = encoder().encode([text])[0][0][:max_tokens].clone()
    return _USER_FEATURES[key]


def sentence_features(text: str) -> torch.Tensor:
    """(384,) MiniLM sentence embedding of a robot utterance or a command."""
    if text not in _SENTENCE_FEATURES:
        _SENTENCE_FEATURES[text] = encoder()([text])[0].clone()
    return _SENTENCE_FEATURES[text]


def precompute_text_features(examples, cfg: HiVLMConfig, batch: int = 128) -> int:
    """Encode every distinct text of the examples' conversations in batches, sorted by length, into
    the caches above (one at a time, a training set's ~10^4 texts cost minutes of the first epoch).
    Returns how many were encoded."""
    texts = sorted({text for ex in examples for _, text in ex.turns} - {t for t, _ in _USER_FEATURES}, key=len)
    for i in range(0, len(texts), batch):
        chunk = texts[i:i + batch]
        tokens, pooled = encoder().encode(chunk)
        for text, x, v in zip(chunk, tokens, pooled):
            _USER_FEATURES[(text, cfg.user_tokens)] = x[:cfg.user_tokens].clone()
            _SENTENCE_FEATURES[text] = v.clone()
    return len(texts)


def token_ids(text: str) -> list[int]:
    """MiniLM WordPiece ids of a text, without [CLS]/[SEP]."""
    return encoder().tokenizer.encode(text).ids[1:-1]


def unintelligible(text: str) -> bool:
    """True when under half of the words are English words MiniLM knows whole (gibberish, other
    languages): then the robot asks again, whatever the model would make of it."""
    words = re.findall(r"[^\W\d_]+", text.lower())
    if not words:
        return True
    vocab = encoder().tokenizer
    known = sum(w.isascii() and vocab.token_to_id(w) is not None for w in words)
    return known < 0.5 * len(words)


def domain_skills(domain: str, seeds=range(200)) -> list[str]:
    """Every command the oracle can ask for in a domain (library tasks, and each object taken alone)."""
    from hirobot_sim.expert import pick_label, place_label

    from .intent import natural_destination

    labels = {"go back to home position"}
    for seed in seeds:
        layout = sample_layout(domain, seed)
        for task in TASKS[domain]:
            try:
                labels.update(step[0] for step in plan(layout, make_task(layout, task)))
            except ValueError:
                pass
        for o in layout.objects:
            labels.add(pick_label(layout, o.id))
            labels.update(place_label(layout, o.id, natural_destination(layout, o.id), first) for first in (True, False))
    return sorted(labels)


def scene_labels(domains) -> list[str]:
    """The grounding head's labels: every pick command of an object of the domains."""
    return sorted({s for d in domains for s in domain_pick_labels(d)})


@functools.lru_cache(maxsize=None)
def domain_pick_labels(domain: str) -> frozenset:
    """The domain's picks of objects (not of a container: the grocery basket is always there)."""
    containers = {f"pick up the {c.label}" for c in sample_layout(domain, 0).containers}
    return frozenset(s for s in domain_skills(domain) if s.startswith("pick up") and s not in containers)


def scene_targets(ep: Episode, labels: list[str]) -> dict:
    """{frame index: (target (K,), weight (K,)) float32} for every camera frame of a demo: per label,
    whether such an object is still to be picked, from the skill history. While its own pick is under
    way the object's entry is unknown (weight 0); so are other domains' labels (trivially absent: they
    would drown the loss of the ones that matter)."""
    import bisect

    from hirobot_sim.expert import pick_label

    layout = sample_layout(ep.domain, ep.seed)
    index = {label: i for i, label in enumerate(labels)}
    remaining = np.zeros(len(labels), np.float32)
    for label in (pick_label(layout, o.id) for o in layout.objects):
        if label in index:
            remaining[index[label]] += 1
    # (from control step, objects still to pick, label being picked)
    timeline = [(0, remaining.copy(), None)]
    segments = sorted(ep.segments, key=lambda seg: seg["start"])
    for i, seg in enumerate(segments):
        label = seg["label"]
        timeline.append((seg["start"], remaining.copy(), index.get(label)))
        retried = i + 1 < len(segments) and segments[i + 1]["label"] == label  # the grasp failed: tried again
        if label in index and not retried:
            remaining[index[label]] -= 1
        timeline.append((seg["end"], remaining.copy(), None))
    starts = [t[0] for t in timeline]
    mine = np.array([label in domain_pick_labels(ep.domain) for label in labels], np.float32)
    out = {}
    for f, step in enumerate(ep.image_steps):
        _, rem, picking = timeline[bisect.bisect_right(starts, int(step)) - 1]
        weight = mine.copy()
        if picking is not None:
            weight[picking] = 0
        out[f] = ((rem > 0).astype(np.float32), weight)
    return out


def build_vocab(texts) -> list[int]:
    ids = {CLS, SEP, PAD, 100}  # 100: [UNK]
    for t in texts:
        ids.update(token_ids(t))
    return sorted(ids)


def done_step(ep: Episode, seg: dict, step: tuple, layout) -> int | None:
    """The control step from which a skill segment's skill is done for the high level, or None where
    nothing in the state says so (go higher, home, a grasp that is tried again). The demos label a
    skill until its motion ends; the closed loop's state reader (closed_loop.done_from_world) counts a
    pick done once the gripper has closed on the object, a put once it lets go, a drive once the base
    stands at its stop: from there the next command is due, though the low level still finishes the
    lift, the back-off or the last centimetres. ``step``: the segment's plan step (label, kind, args...),
    ``layout``: the episode's (planned_segments yields both)."""
    state = ep.state[seg["start"]:seg["end"]]
    if step[1] == "drive":
        arrived = pose_at(state[:, -3:], step[2])
        return seg["start"] + int(np.flatnonzero(~arrived)[-1]) + 1 if arrived[-1] and not arrived.all() else None
    for g in state[:, gripper_dims(len(layout.arms))].T >= 0.5:  # per arm: closed
        if step[1] == "pick" and not g[0] and g[-1]:
            return seg["start"] + int(np.flatnonzero(~g)[-1]) + 1
        if step[1] == "place" and g[0] and not g[-1]:
            return seg["start"] + int(np.flatnonzero(g)[-1]) + 1
    return None


def planned_segments(ep: Episode):
    """(layout, segment, commands done before it, its plan step) for each skill segment of a demo that
    its task's plan holds; injected corrective primitives are not high-level decisions and are left out,
    nor are the moves to the start pose before picks and drives (``--ready-before-picks``,
    ``--ready-before-drives``: homes before the last)."""
    layout = sample_layout(ep.domain, ep.seed)
    steps = {step[0]: step for step in plan(layout, ep.task)}
    planned = [seg for seg in ep.segments if seg["label"] in steps]
    done = []
    for i, seg in enumerate(planned):
        if seg["label"] == HOME and i + 1 < len(planned):
            continue
        yield layout, seg, list(done), steps[seg["label"]]
        done.append(seg["label"])


def moments(ep: Episode, rng: random.Random, per_segment: int = 2):
    """(frame index, commands done before, the ongoing command or None) inside each skill segment of
    a demo; a frame after the skill's done_step has it done and nothing ongoing."""
    segments = list(planned_segments(ep))
    for i, (layout, seg, done, step) in enumerate(segments):
        retried = i + 1 < len(segments) and segments[i + 1][1]["label"] == seg["label"]  # the grasp failed
        finished = None if retried else done_step(ep, seg, step, layout)
        lo, hi = seg["start"] + MARGIN_STEPS, seg["end"] - MARGIN_STEPS
        frames = [f for f in range(len(ep.image_steps)) if lo <= ep.image_steps[f] <= hi and (
            finished is None or abs(int(ep.image_steps[f]) - finished) > MARGIN_STEPS)]
        for f in rng.sample(frames, min(per_segment, len(frames))):
            if finished is not None and ep.image_steps[f] > finished:
                yield f, done + [seg["label"]], None
            else:
                yield f, list(done), seg["label"]


def build_examples(episodes, generator: Generator, evaluation: bool = False, per_segment: int = 2,
                   seed: int = 0, synthetic: bool = True) -> list[Example]:
    """Conversations at demo moments. ``synthetic=False``: the ablation without p_gen, where the only
    words are each demo's own task prompt (the labelled segments alone)."""
    rng = random.Random(seed)
    out = []
    for ep in episodes:
        layout = sample_layout(ep.domain, ep.seed)
        for frame, done, ongoing in moments(ep, rng, per_segment):
            if synthetic:
                examples = generator.moment_examples(layout, done, evaluation)
            else:
                examples = [generator.plain_example(layout, ep.task.name, done, evaluation)]
            for ex in examples:
                if ex is None:
                    continue
                ex.episode, ex.frame = ep.name, frame
                if synthetic and not evaluation and rng.random() < FAILED_ATTEMPT_SHARE:
                    ex.turns = failed_attempt(layout, ex, rng) or ex.turns
                # the ongoing command was already issued (the node's history holds it from the moment
                # it is sent): keep issuing it. Any acceptable ongoing command, not only the oracle's
                # first choice: else a pick in the history almost always meant "picked", and the model
                # commanded the put a second into the pick, whatever the gripper held
                if ex.response == "none" and ongoing in ex.acceptable and rng.random() < 0.5:
                    ex.turns = ex.turns + [["command", ongoing]]
                    ex.command = ongoing
                out.append(ex)
    return out


def oversample(examples: list, spec: str) -> list:
    """``spec`` "SCENARIO=K,...": each example of those scenario types K times over (a weak scenario's
    weight in the next-token loss); "" leaves ``examples`` as they are."""
    out = list(examples)
    for item in filter(None, spec.split(",")):
        scenario, _, times = item.partition("=")
        if scenario not in SCENARIOS or not times.isdigit() or int(times) < 1:
            raise ValueError(f"--oversample {item!r}: expected SCENARIO=K with K >= 1 and SCENARIO one of {sorted(SCENARIOS)}")
        out += [ex for ex in examples if ex.scenario == scenario] * (int(times) - 1)
    return out


def flat_words(ep: Episode, generator: Generator, per_segment: int = 4) -> list[tuple[int, int, list[str]]]:
    """The paper's "flat VLA with synthetic data": [(start step, end step, user words)] per planned
    skill segment of a demo, the latest user words of p_gen conversations at that moment for which
    the segment's skill is an acceptable next command (not the unclear ones the robot asks about, nor
    those on top of an earlier interjection: what they ask for depends on the words before them, which
    a flat policy never sees). A flat policy gets those words instead of the command (closed_loop's
    ``flat`` methods give it the user's latest words)."""
    out = []
    for layout, seg, done, _ in planned_segments(ep):
        words = set()
        for _ in range(per_segment):
            for ex in generator.moment_examples(layout, done):
                users = [text for who, text in ex.turns if who == "user"]
                if users and seg["label"] in ex.acceptable and ex.response != "clarification" and not ex.follows:
                    words.add(users[-1])
        out.append((seg["start"], seg["end"], sorted(words)))
    return out


def chw_frame(image: np.ndarray, size: int) -> np.ndarray:
    """An (H, W, 3) uint8 image -> (3, size, size) uint8, resized the one way every frame the model
    reads is (area averaging: demo frames, rollouts, live images)."""
    import cv2

    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {image.shape}")
    return np.ascontiguousarray(cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA).transpose(2, 0, 1))


def overview_frames(ep: Episode, indices, size: int) -> dict:
    """{(episode name, frame index): (3, size, size) uint8} of the episode's overview camera."""
    frames = ep.images[OVERVIEW_CAMERA[ep.domain]]
    return {(ep.name, i): chw_frame(frames[i], size) for i in sorted(set(indices))}


def frame_state(ep: Episode, frame: int) -> np.ndarray:
    """(S,) the joint state when camera frame ``frame`` was taken."""
    return ep.state[min(int(ep.image_steps[frame]), len(ep.state) - 1)]


def robot_state(state, dim: int) -> torch.Tensor | None:
    """A joint state (S,) -> (dim,) float, zero-padded (HiVLMConfig.state_dim); None when there is
    none or it is not finite (the model then goes without: its state token is masked)."""
    if state is None:
        return None
    x = torch.as_tensor(np.asarray(state, np.float32).reshape(-1))
    if len(x) > dim:
        raise ValueError(f"a {len(x)}-D joint state does not fit the model's state_dim {dim}")
    if not torch.isfinite(x).all():
        return None
    return torch.nn.functional.pad(x, (0, dim - len(x)))


def demo_conversations(demos, domains, size: int, generator: Generator, synthetic: bool = True,
                       evaluation: bool = False, episodes_per_domain: int = 0, seed: int = 0, labels=()):
    """(examples, frames, scene targets, joint states, episodes) from a DemoDataset folder, one episode
    in memory at a time; frames, targets and states are keyed by (episode name, frame index), targets
    only given ``labels``."""
    from hirobot_sim.episodes import DemoDataset

    examples, frames, scenes, states, count = [], {}, {}, {}, 0
    for domain in domains:
        ds = DemoDataset(demos, domain=domain)
        n = min(len(ds), episodes_per_domain) if episodes_per_domain else len(ds)
        for i in range(n):
            ep = ds.episode(i)
            exs = build_examples([ep], generator, evaluation=evaluation, synthetic=synthetic, seed=seed + count)
            frames.update(overview_frames(ep, [e.frame for e in exs], size))
            states.update({(ep.name, e.frame): frame_state(ep, e.frame) for e in exs})
            if labels:
                targets = scene_targets(ep, list(labels))
                scenes.update({(ep.name, e.frame): targets[e.frame] for e in exs})
            examples += exs
            count += 1
    return examples, frames, scenes, states, count


def image_tensor(image: np.ndarray, size: int) -> torch.Tensor:
    """A live (H, W, 3) uint8 image -> (1, 3, size, size) float in [0, 1]."""
    return torch.from_numpy(chw_frame(image, size)).float().div_(255.0)[None]


def encode_turns(turns: list, cfg: HiVLMConfig) -> dict:
    """Conversation turns -> ctx tensors (unbatched): features (C, 384), role, age, pos (C,)."""
    turns = [t for t in turns if t[0] in ROLES]
    if len(turns) > cfg.max_turns:  # the first prompt stays: it says what the task is
        turns = turns[:1] + turns[-(cfg.max_turns - 1):]
    feats, role, age, pos = [], [], [], []
    recent = {i for i in [j for j, t in enumerate(turns) if t[0] == "command"][-cfg.recent_commands:]} if cfg.recent_commands else set()
    for i, (who, text) in enumerate(turns):
        ago = len(turns) - 1 - i
        words = who == "user" or i in recent  # the words matter: which object, which container
        x = user_features(text, cfg.user_tokens) if words else sentence_features(text)[None]
        at = list(range(len(x)))
        if who == "user" and cfg.user_sentence_token:
            x = torch.cat([x, sentence_features(text)[None]])
            at.append(cfg.user_tokens)
        feats.append(x)
        role += [ROLES[who]] * len(x)
        age += [ago] * len(x)
        pos += at
    if not feats:
        feats, role, age, pos = [torch.zeros(1, cfg.text_dim)], [ROLES["user"]], [0], [0]
    return {"ctx": torch.cat(feats), "ctx_role": torch.tensor(role), "ctx_age": torch.tensor(age),
            "ctx_pos": torch.tensor(pos)}


def answer_tokens(command: str, utterance: str, cfg: HiVLMConfig, index: dict) -> torch.Tensor:
    """[CLS] command [SEP] utterance [SEP] as sub-vocabulary indices (utterance first with
    cfg.utterance_first)."""
    cmd = token_ids(command)[: cfg.max_command_tokens]
    utt = token_ids(utterance)[: cfg.max_utterance_tokens] if utterance else []
    unk = index[100]
    first, second = (utt, cmd) if cfg.utterance_first else (cmd, utt)
    return torch.tensor([index[CLS]] + [index.get(t, unk) for t in first] + [index[SEP]]
                        + [index.get(t, unk) for t in second] + [index[SEP]])


def collate(items: list) -> dict:
    """Pad conversations and answers of a list of samples into a batch."""
    b = len(items)
    c = max(len(it["ctx"]) for it in items)
    a = max(len(it["suffix"]) for it in items)
    out = {"images": torch.stack([it["images"] for it in items]),
           "ctx": torch.zeros(b, c, items[0]["ctx"].shape[1]), "ctx_mask": torch.zeros(b, c, dtype=torch.bool),
           "suffix": torch.zeros(b, a, dtype=torch.long), "suffix_mask": torch.zeros(b, a, dtype=torch.bool)}
    for k in ("ctx_role", "ctx_age", "ctx_pos"):
        out[k] = torch.zeros(b, c, dtype=torch.long)
    for i, it in enumerate(items):
        n = len(it["ctx"])
        out["ctx"][i, :n] = it["ctx"]
        out["ctx_mask"][i, :n] = True
        for k in ("ctx_role", "ctx_age", "ctx_pos"):
            out[k][i, :n] = it[k]
        m = len(it["suffix"])
        out["suffix"][i, :m] = it["suffix"]
        out["suffix_mask"][i, :m] = True
    if "scene" in items[0]:
        out["scene"] = torch.stack([it["scene"] for it in items])
        out["scene_weight"] = torch.stack([it["scene_weight"] for it in items])
    if "state" in items[0]:
        out["state"] = torch.stack([it["state"] for it in items])
        out["state_mask"] = torch.tensor([it["state_known"] for it in items])
    return out


class Conversations(torch.utils.data.Dataset):
    def __init__(self, examples: list[Example], frames: dict, cfg: HiVLMConfig, scenes: dict | None = None,
                 states: dict | None = None):
        self.examples, self.frames, self.cfg, self.scenes = examples, frames, cfg, scenes or {}
        self.states = states or {}
        self.index = {tok: i for i, tok in enumerate(cfg.vocab)}

    def __len__(self) -> int:
        return len(self.examples)

    def __getitem__(self, i: int) -> dict:
        ex = self.examples[i]
        item = encode_turns(ex.turns, self.cfg)
        item["images"] = torch.from_numpy(self.frames[(ex.episode, ex.frame)]).float().div_(255.0)
        item["suffix"] = answer_tokens(ex.command, ex.utterance, self.cfg, self.index)
        if self.scenes:
            target, weight = self.scenes[(ex.episode, ex.frame)]
            item["scene"], item["scene_weight"] = torch.from_numpy(target), torch.from_numpy(weight)
        if self.cfg.state_dim:
            state = robot_state(self.states.get((ex.episode, ex.frame)), self.cfg.state_dim)
            item["state_known"] = state is not None
            item["state"] = state if state is not None else torch.zeros(self.cfg.state_dim)
        return item
