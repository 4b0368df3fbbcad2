"""Running the high level: overview image + conversation -> (command, utterance).

The command is decoded greedily inside a trie of the domain's skill labels, so it is always one the low
level was trained on; the utterance inside a trie of p_gen's replies (``pgen.replies``: the sentences it
was taught, with every object name the domain has), or, with ``constrain_utterances`` off, as free text
over the model's vocabulary, which garbles the names it has to copy. With ``affordances`` and
a grounding head (HiVLMConfig.scene_labels) the trie holds only the skills the image affords, as the
model itself sees it: picks of objects still there, puts of the object the latest pick was for, the
rest always (SayCan's affordance idea, from the VLM's own head instead of a value function). Shared
by the ROS node, the evaluation and the benchmark, so all three run exactly the same inference.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass

import numpy as np
import torch

from hirobot_common.checkpoint import load_checkpoint
from hirobot_sim.expert import DRIVE_STOPS, SKILL_STOPS, pose_at

from .configuration_hi_vlm import DEMO_ORDER_ROWS, PLAIN_TASK, HiVLMConfig
from .data import encode_turns, image_tensor, robot_state, token_ids, unintelligible
from .intent import FINISH_ENDS, FINISH_KEEPS, HOME
from .modeling_hi_vlm import CLS, SEP, HiVLM
from .pgen import ALSO_REPLY, CLARIFY, LEAVE_REPLY, STOP_REPLY, replies


def load_high_level(path) -> tuple[HiVLM, dict]:
    return load_checkpoint(path, "hi_vlm", HiVLMConfig, HiVLM, "high-level", "python -m hirobot_high.train")


@dataclass
class Decision:
    command: str
    utterance: str
    prefill_s: float
    command_s: float       # prefill + command tokens: when the low level can have it
    total_s: float
    command_tokens: int
    utterance_tokens: int


def tidy(text: str) -> str:
    """WordPiece decoding of an uncased vocabulary -> a sentence ("ok, i ' ll go ." -> "Ok, I'll go.")."""
    text = re.sub(r"\s*'\s*", "'", text.strip())
    text = re.sub(r"\s*-\s*", "-", text)
    text = re.sub(r"\s+([.,?!])", r"\1", text)
    text = re.sub(r"\bi\b", "I", text)
    text = re.sub(r"([.?!]\s+)([a-z])", lambda m: m.group(1) + m.group(2).upper(), text)
    for name in ("kitkat", "twix", "skittles"):
        text = re.sub(rf"\b{name}\b", {"kitkat": "KitKat", "twix": "Twix", "skittles": "Skittles"}[name], text)
    return text[:1].upper() + text[1:]


class PhraseTrie:
    """Token sequences of phrases (skill labels, replies; each ending in [SEP]) in sub-vocabulary indices;
    ``labels`` maps each sequence back to its phrase. "" is the empty answer (a bare [SEP])."""

    def __init__(self, labels: list[str], index: dict, max_tokens: int | None = None):
        self.root: dict = {}
        self.labels = {}
        for label in labels:
            ids = [index[t] for t in token_ids(label) if t in index]
            if len(ids) != len(token_ids(label)) or (max_tokens is not None and len(ids) >= max_tokens):
                continue  # a word the model cannot write, or longer than its answers: never a training target
            node = self.root
            for t in ids + [index[SEP]]:
                node = node.setdefault(t, {})
            self.labels[tuple(ids)] = label
        if not self.labels:
            raise ValueError("none of the skill labels can be written with this model's vocabulary")


def put_object(label: str) -> str | None:
    """The object a put command moves ("put the roast beef on the bread" -> "roast beef")."""
    m = re.match(r"put the (.+?) (?:in|on) ", label)
    return m.group(1) if m else None


def gripper_allows(labels: list[str], holding: bool | None) -> list[str]:
    """What the gripper's object detection allows: while it holds something no pick (the hand is
    full), while it holds nothing no put (there is nothing to put); not known (None), everything."""
    if holding is None:
        return labels
    ruled = "pick up " if holding else "put "
    return [label for label in labels if not label.startswith(ruled)]


def base_pose(state) -> np.ndarray | None:
    """The base's x, y, yaw from a joint state (World.state's last three); None where it is not known
    (no state, too short, not finite)."""
    state = None if state is None else np.asarray(state, np.float64).reshape(-1)
    if state is None or len(state) < 3 or not np.isfinite(state).all():
        return None
    return state[-3:]


def drive_allows(labels: list[str], issued, state) -> list[str]:
    """While the latest command is a drive and the base does not yet stand at its stop (DRIVE_STOPS;
    the joint state's base x, y, yaw, World.state's last three), no pick or put: the VLM does not
    reliably tell a drive's end (in the closed loop it picked a second into "go to the shelf", 0.3 m
    short, misled by grippers the low level's drive had closed a third), and the low level cannot pick
    from there. Once a pick or put has been sent, a base drifting off its stop rules nothing out. No
    state (None, not finite), everything."""
    stop = DRIVE_STOPS.get(issued[-1]) if len(issued) else None
    base = base_pose(state)
    if stop is None or base is None or pose_at(base, stop):
        return labels
    return [label for label in labels if not label.startswith(("pick up ", "put "))]  # as gripper_allows reads them


def place_allows(labels: list[str], state, radius_m: float = 0.3) -> list[str]:
    """No skill that is done at one stop only (SKILL_STOPS: the basket's, at the checkout table) while the
    base (the joint state's last three, x y yaw) stands farther than ``radius_m`` from that stop: the
    VLM asked for the basket at the shelf, a drive early (README). The radius, not the drive's 5 cm, so
    that the base's creep during arm skills rules nothing out. No state (None, not finite), everything."""
    base = base_pose(state)
    if base is None:
        return labels
    x, y = base[0], base[1]
    return [label for label in labels
            if label not in SKILL_STOPS or np.hypot(x - SKILL_STOPS[label][0], y - SKILL_STOPS[label][1]) <= radius_m]


def affordable_skills(skills: list[str], scene_labels, scene: torch.Tensor, issued=(),
                      threshold: float = 0.5, gate_puts: bool = False, holding: bool | None = None) -> list[str]:
    """The skills allowed by the grounding head's ``scene`` (K,) probabilities (still to pick) and the
    commands ``issued`` so far (oldest first): picks of objects the head sees, puts of the object the
    latest pick was for, every other skill, and the latest command itself whatever the head says (its
    own pick hides the object). ``gate_puts``: a put only once the grasp holds, even when the put is
    under way: a grasp that missed leaves the object on the table, and the pick is tried again instead
    of carrying nothing to the bin. Whether it holds is the gripper's ``holding`` (its object
    detection), and no pick while it does (the hand is full); not known (None), it is the head no
    longer seeing the picked object lying there, which lags the grasp by seconds."""
    mine = [i for i, label in enumerate(scene_labels) if label in skills]  # other domains' entries are untrained
    available = {scene_labels[i] for i in mine if scene[i] > threshold}
    picked = next((c for c in reversed(issued) if c.startswith("pick up ")), None)
    gripper = gate_puts and holding is not None
    out = []
    for label in skills:
        if label in scene_labels:
            ok = label in available
        elif put_object(label) is not None:
            ok = picked is not None and picked.endswith(" " + put_object(label))
            if gate_puts and not gripper and ok and picked in available:
                continue  # even when under way: the grasp missed, or the object fell
        else:
            ok = True
        if ok or (issued and label == issued[-1]):
            out.append(label)
    return gripper_allows(out, holding) if gripper else out  # even the command under way


def put_under_way_last(turns: list, holding: bool | None) -> list:
    """The turns in the order p_gen writes them (data.build_examples): there a command before the user's
    words was done before they came, and the one under way comes last. The node's history holds a
    command from the moment it is sent, so a put still under way when the user spoke (the gripper
    still holds its object) sits before their words, where it reads as done: it is moved after them."""
    if not holding:
        return turns
    last = max((i for i, (who, _) in enumerate(turns) if who == "command"), default=None)
    if last is None or put_object(turns[last][1]) is None or all(who != "user" for who, _ in turns[last + 1:]):
        return turns
    return turns[:last] + turns[last + 1:] + [turns[last]]


def _reply_pattern(template: str) -> re.Pattern:
    return re.compile(re.escape(template).replace(re.escape("{thing}"), "(.+)") + "$")


_LEAVE, _GET = _reply_pattern(LEAVE_REPLY), _reply_pattern(ALSO_REPLY)


def word_rules_out(turns: list, picks, domain: str) -> set:
    """The picks among ``picks`` that the robot's own word rules out, which its commands keep to: an
    object it has said it will leave (p_gen's LEAVE_REPLY) and not since said it will get (ALSO_REPLY),
    and after it has said it will stop (STOP_REPLY: intent's "finish") every new pick but FINISH_KEEPS' and
    those it has said since it will get; FINISH_KEEPS' too once the put that ends it (FINISH_ENDS, the
    sandwich's top slice) has been commanded, before the stop or after it. A reply names an object as the
    words did ("napkin", "brown roast beef"); a pick is of it where one name ends the other."""
    left, added, finished, ended = set(), set(), False, False
    for who, text in turns:
        if who == "command" and text == FINISH_ENDS.get(domain):
            ended = True
        if who != "robot":
            continue
        if text == STOP_REPLY[domain]:
            finished, added = True, set()
            continue
        m = _LEAVE.match(text) or _GET.match(text)
        if m is None:
            continue
        thing = m.group(1)
        named = {p for p in picks if p.startswith("pick up the ") and
                 (p[12:] == thing or p[12:].endswith(" " + thing) or thing.endswith(" " + p[12:]))}
        if m.re is _LEAVE:
            left, added = left | named, added - named
        else:
            left, added = left - named, added | named
    if finished:
        left |= {p for p in picks if p.startswith("pick up ") and (ended or p != FINISH_KEEPS.get(domain))} - added
    return left


def plain_turns(turns: list, domain: str) -> list:
    """``turns`` with the user's words (and the robot's answers to them) replaced by the plain task's
    (PLAIN_TASK): what the robot has done, asked for by nobody in particular."""
    return [["user", PLAIN_TASK[domain]]] + [list(turn) for turn in turns if turn[0] == "command"]


class HighLevelRunner:
    """``affordances``: constrain commands to what the grounding head sees (when the checkpoint has one,
    in the domains its meta lists as ``affordance_domains``, those where the head was measured to see
    well; README: it is what makes the pretrained eyes count). ``constrain_utterances``: say only p_gen's
    replies, the likeliest by a beam search ``utterance_beams`` wide (off: free text, greedy).
    ``demo_order_margin``: a new pick goes to the object the demos take first among the afforded picks the
    VLM scores within this many nats of its own (``_in_demo_order``; None: the checkpoint meta's
    ``demo_order_margins``; 0: off). ``put_last``: a put still under way when the user spoke is read
    after their words, where p_gen writes a command under way (``put_under_way_last``). ``keep_word``: no
    pick that the robot's own word rules out, said before or with it (``word_rules_out``).
    ``grip_gate``: no pick while the gripper holds something, no put while it holds nothing
    (``gripper_allows``, in every domain; the put gate, which also reads the head, is bussing's alone).
    ``drive_gate``: no pick or put while a drive is under way, until the base stands at its stop
    (``drive_allows``, from the joint state's base pose: grocery). ``place_gate``: no basket skill away
    from the checkout table (``place_allows``: grocery).
    ``look``: a look checkpoint of the domain (look.py: the overview camera's shelf, at full resolution,
    when the base arrives there); then no pick of an item it did not see there, or has seen gone since its put
    (``look_threshold``: None, the look checkpoint's).
    ``home_margin``: a first home needs the VLM to score it this many nats above the likeliest afforded
    pick, else that pick (``_home_or_pick``; None: the checkpoint meta's ``home_margins``; 0: off).
    ``words_margin``: the demo-order choice also weighs the afforded picks whose score the user's words
    push down at most this many nats more than its own command's, against the plain task's words
    (``_in_demo_order``; None: the checkpoint meta's ``words_margins``; 0: off; off, too, with the
    demo-order choice off)."""

    def __init__(self, checkpoint, domain: str, threads: int = 1, affordances: bool = True,
                 affordance_threshold: float = 0.5, gate_puts: bool | None = None, constrain_utterances: bool = True,
                 utterance_beams: int = 4, demo_order_margin: float | None = None, put_last: bool = True,
                 keep_word: bool = True, home_margin: float | None = None, grip_gate: bool = True,
                 words_margin: float | None = None, drive_gate: bool = True, look=None, look_threshold: float | None = None,
                 place_gate: bool = True):
        if threads:
            torch.set_num_threads(threads)
        self.model, self.meta = load_high_level(checkpoint)
        self.cfg: HiVLMConfig = self.model.cfg
        self.domain = domain
        skills = self.meta.get("skills", {}).get(domain)
        if not skills:
            raise ValueError(f"the high-level checkpoint knows no skills of domain {domain!r}")
        self.skills = skills
        self.index = {tok: i for i, tok in enumerate(self.cfg.vocab)}
        self.trie = PhraseTrie(skills, self.index)
        # with the empty answer, so a checkpoint that cannot write a reply stays silent
        self.reply_trie = PhraseTrie(replies(domain) + [""], self.index, self.cfg.max_utterance_tokens) \
            if constrain_utterances else None
        if utterance_beams < 1:
            raise ValueError(f"utterance_beams must be at least 1, not {utterance_beams}")
        self.utterance_beams = utterance_beams
        self.affordances = (affordances and self.model.scene_head is not None
                            and domain in self.meta.get("affordance_domains", [domain]))
        self.affordance_threshold = affordance_threshold
        # None: the checkpoint's choice (meta put_gate_domains, see affordable_skills)
        self.gate_puts = domain in self.meta.get("put_gate_domains", []) if gate_puts is None else gate_puts
        # None: the checkpoint's choice (meta demo_order_margins, see _in_demo_order); 0: off
        self.demo_order_margin = self.meta.get("demo_order_margins", {}).get(domain, 0.0) \
            if demo_order_margin is None else demo_order_margin
        if self.demo_order_margin and domain not in DEMO_ORDER_ROWS:
            raise ValueError(f"no demo order is known for domain {domain!r} (DEMO_ORDER_ROWS)")
        # None: the checkpoint's choice (meta words_margins, see _in_demo_order); 0: off
        self.words_margin = self.meta.get("words_margins", {}).get(domain, 0.0) if words_margin is None else words_margin
        if self.words_margin and domain not in PLAIN_TASK:
            raise ValueError(f"no plain task is known for domain {domain!r} (PLAIN_TASK)")
        if self.words_margin and not self.demo_order_margin:  # it only widens the demo-order choice
            if words_margin:
                raise ValueError(f"words_margin {words_margin} needs the demo-order choice, which demo_order_margin 0 turns off")
            self.words_margin = 0.0  # the checkpoint's, with that choice off here
        self.put_last, self.keep_word, self.grip_gate, self.drive_gate = put_last, keep_word, grip_gate, drive_gate
        self.place_gate = place_gate
        # None: the checkpoint's choice (meta home_margins, see _home_or_pick); 0: off
        self.home_margin = self.meta.get("home_margins", {}).get(domain, 0.0) if home_margin is None else home_margin
        self.look = None
        if look is not None:
            from .look import Look
            self.look = Look(look, domain, look_threshold)
        self._tries: dict = {}
        from .data import encoder
        self.tokenizer = encoder().tokenizer

    def decide(self, image, turns: list, on_command=None, state=None, holding: bool | None = None) -> Decision:
        """``image``: (H, W, 3) uint8 overview camera; ``turns``: [[role, text]] oldest first;
        ``state``: the robot's joint state (World.state layout), used when the model takes it
        (HiVLMConfig.state_dim; None or not finite: decided without it) and by the drive gate;
        ``holding``: whether the gripper holds an object (its object detection, for the put gate and
        ``grip_gate``; None: not known).
        ``on_command(label)`` is called as soon as the command is final, before decide returns: after the
        utterance, which binds it with ``keep_word``."""
        t0 = time.perf_counter()
        sent = turns
        if self.put_last:
            turns = put_under_way_last(turns, holding)
        seen = self.see(image)
        cache, mask, scene = self.prefill(image, turns, state, seen)
        t_prefill = time.perf_counter() - t0
        issued = [text for who, text in turns if who == "command"]
        labels = affordable_skills(self.skills, self.cfg.scene_labels, scene[0], issued, self.affordance_threshold,
                                   self.gate_puts, holding) if self.affordances else self.skills
        if self.grip_gate:
            labels = gripper_allows(labels, holding)
        if self.drive_gate:
            labels = drive_allows(labels, issued, state)
        if self.place_gate:
            labels = place_allows(labels, state)
        if self.look is not None:
            there = self.look.update(image, issued, state, holding)
            if there is not None:  # the pick under way stays, whatever the look said
                labels = [label for label in labels if label not in self.look.labels or label in there
                          or (issued and label == issued[-1])]
        if self.keep_word:
            ruled = word_rules_out(turns, labels, self.domain)
            labels = [label for label in labels if label not in ruled]
        sep = self.index[SEP]
        dec = {}

        def start_command():
            dec.update(token=torch.tensor([self.index[CLS]]), pos=0, cache=cache, mask=mask)

        def next_logits():
            logits, dec["cache"], dec["mask"] = self.model.step(dec["token"], dec["pos"], dec["cache"], dec["mask"])
            dec["pos"] += 1
            return logits[0]

        def decode_in(phrases: PhraseTrie) -> tuple[str, int]:  # only continuations that stay inside the trie
            node, ids = phrases.root, []
            while True:
                logits = next_logits()
                allowed = torch.tensor(list(node))
                choice = int(allowed[logits[allowed].argmax()])
                node = node[choice]
                dec["token"] = torch.tensor([choice])
                if choice == sep:
                    return phrases.labels[tuple(ids)], len(ids) + 1
                ids.append(choice)

        def decode_best(phrases: PhraseTrie) -> tuple[str, int]:
            """The phrase of highest log-likelihood, by beam search in the trie. Greedy, a first word that
            misses ("Sorry" for "Ok, I'll stop here.") would hold the rest of the answer to the sentences
            that start with it, and one of those (asking to repeat) is then said while the robot acts."""
            start = dec["pos"]
            beams = [(0.0, [], phrases.root)]  # (log-likelihood, ids, trie node), all equally long
            best = None                        # (log-likelihood, ids, cache, mask) of a finished phrase
            while beams:
                logits, cache, mask = self.model.step(dec["token"], dec["pos"], dec["cache"], dec["mask"])
                dec["pos"] += 1
                logp = torch.log_softmax(logits, -1)
                grown = []
                for b, (score, ids, node) in enumerate(beams):
                    for t, child in node.items():
                        total = score + float(logp[b, t])
                        if t != sep:
                            grown.append((total, b, ids + [t], child))
                        elif best is None or total > best[0]:
                            best = (total, ids, [(k[b:b + 1], v[b:b + 1]) for k, v in cache], mask[b:b + 1])
                # a phrase only loses likelihood as it grows: none below the best finished one can win
                grown = sorted((g for g in grown if best is None or g[0] > best[0]), key=lambda g: -g[0])[:self.utterance_beams]
                rows = torch.tensor([b for _, b, _, _ in grown], dtype=torch.long)
                beams = [(total, ids, node) for total, _, ids, node in grown]
                dec["token"] = torch.tensor([ids[-1] for _, ids, _ in beams], dtype=torch.long)
                dec["cache"] = [(k[rows], v[rows]) for k, v in cache]
                dec["mask"] = mask[rows]
            _, ids, dec["cache"], dec["mask"] = best
            # what follows goes on after this phrase's [SEP], not after the longest beam tried
            dec["token"], dec["pos"] = torch.tensor([sep]), start + len(ids) + 1
            return phrases.labels[tuple(ids)], len(ids) + 1

        def decode_utterance() -> tuple[str, int]:
            if self.reply_trie is not None:
                return decode_best(self.reply_trie)
            ids = []
            for _ in range(self.cfg.max_utterance_tokens):
                choice = int(next_logits().argmax())
                dec["token"] = torch.tensor([choice])
                if choice == sep:
                    break
                ids.append(choice)
            dec["token"] = torch.tensor([sep])  # a cut-off utterance still ends the part
            return tidy(self.tokenizer.decode([self.cfg.vocab[i] for i in ids])), len(ids) + 1

        def choose_command(labels: list, said) -> tuple[str, int]:
            trie = self._trie(labels)
            command, tokens = decode_in(trie)
            scores = None  # whole-label scores, once a rule has needed them
            if self.home_margin and command == HOME and said is None and (not issued or issued[-1] != HOME):
                command, scores = self._home_or_pick(trie, cache, mask)
            if self.demo_order_margin and self.affordances and command.startswith("pick up ") and said is None \
                    and (not issued or command != issued[-1]):  # a new pick: one under way is kept, not re-ranked
                command = self._in_demo_order(seen, command, trie, cache, mask, scores, turns, state)
            return command, tokens

        start_command()
        said = decode_utterance() if self.cfg.utterance_first else None
        command, cmd_tokens = choose_command(labels, said)
        if said is None and turns is not sent:
            # the words are answered as they came: with the put last, p_gen's order says no reply is due
            dec["cache"], dec["mask"], _ = self.prefill(image, sent, state, seen)
            dec["token"], dec["pos"] = torch.tensor([self.index[CLS]]), 0
            for tok in [self.index[t] for t in token_ids(command)] + [sep]:
                next_logits()
                dec["token"] = torch.tensor([tok])
        utterance, utt_tokens = said if said is not None else decode_utterance()
        if turns and turns[-1][0] == "user" and unintelligible(turns[-1][1]):
            utterance = CLARIFY  # not understood: ask, never act on a guess of what it meant
        if self.keep_word and utterance:
            # its word said now binds this command too ("Ok, I'll leave the napkin." with the napkin's pick)
            ruled = word_rules_out(turns + [["robot", utterance]], labels, self.domain)
            if command in ruled and len(ruled) < len(labels):
                start_command()
                command, cmd_tokens = choose_command([label for label in labels if label not in ruled], said)
        t_cmd = time.perf_counter() - t0
        if on_command is not None:
            on_command(command)
        return Decision(command, utterance, t_prefill, t_cmd, time.perf_counter() - t0, cmd_tokens, utt_tokens)

    def _home_or_pick(self, trie: PhraseTrie, cache, mask) -> tuple[str, dict | None]:
        """Home, or the likeliest afforded pick where the VLM scores home (whole label) less than
        ``home_margin`` nats above it: the first home with work left was a near tie that the history
        then kept (README). Also returns the whole-label scores it took (None: no pick to weigh)."""
        picks = [label for label in trie.labels.values() if label.startswith("pick up ")]
        if not picks:
            return HOME, None
        scores = self._label_log_likelihoods([HOME] + picks, cache, mask)
        best = max(picks, key=scores.get)
        return (HOME if scores[HOME] - scores[best] >= self.home_margin else best), scores

    def _in_demo_order(self, seen, command: str, trie: PhraseTrie, cache, mask, scores: dict | None = None,
                       turns: list = (), state=None) -> str:
        """Of the afforded picks the VLM scores (whole label, log-likelihood) within ``demo_order_margin``
        nats of its own ``command``, the one its demos' order takes first: the low level takes that one
        far better (README: of the farthest of several objects 0.86, of a nearer one 0.55). Where each
        object lies is where the grounding head sees it (its per-token evidence, DEMO_ORDER_ROWS).
        With ``words_margin``, also those the user's words push down no more than they push ``command``
        (each pick's score on ``turns`` less its score on the plain task's words, ``plain_turns``, within
        ``words_margin`` of the command's): the VLM's own preferences (trash first) cancel out, and what
        the words rule out ("don't touch the bowl") stays out. "Only the trash" it carries poorly
        (docs/experiments.md): a dish it lets in there can be sent.
        ``seen``: the frame's image tokens (``see``); ``scores``: whole-label scores already taken for
        this prefix (``_home_or_pick``'s), reused."""
        picks = [label for label in trie.labels.values() if label.startswith("pick up ") and label in self.cfg.scene_labels]
        if len(picks) < 2 or command not in picks:  # nothing to choose from, or a pick the head has no entry for
            return command
        if scores is None:
            scores = self._label_log_likelihoods(picks, cache, mask)
        near = [label for label in picks if scores[label] >= scores[command] - self.demo_order_margin]
        if self.words_margin:
            plain_cache, plain_mask, _ = self.prefill(None, plain_turns(turns, self.domain), state, seen)
            plain = self._label_log_likelihoods(picks, plain_cache, plain_mask)
            pushed = {label: scores[label] - plain[label] for label in picks}
            near += [label for label in picks if label not in near and pushed[label] >= pushed[command] - self.words_margin]
        with torch.no_grad():
            evidence = self.model.scene_head.evidence(seen[1])[0]  # (G*G, K)
        grid = self.cfg.image_grid
        rows = torch.arange(grid * grid, dtype=torch.float32) // grid
        row = {label: float((evidence[:, self.cfg.scene_labels.index(label)].softmax(0) * rows).sum()) for label in near}
        first = max if DEMO_ORDER_ROWS[self.domain] == "bottom" else min
        return first(near, key=row.get)

    def _label_log_likelihoods(self, labels: list[str], cache, mask) -> dict:
        """{label: log-likelihood of it as the command} for the prefix's ``cache`` / ``mask``, teacher-forced
        in one batch (shorter labels padded after their [SEP], which ends their sum)."""
        sep = self.index[SEP]
        seqs = [[self.index[t] for t in token_ids(label)] + [sep] for label in labels]
        n, longest = len(seqs), max(len(q) for q in seqs)
        targets = torch.tensor([q + [sep] * (longest - len(q)) for q in seqs])
        alive = torch.tensor([[j < len(q) for j in range(longest)] for q in seqs])
        cache = [(k.expand(n, *k.shape[1:]), v.expand(n, *v.shape[1:])) for k, v in cache]
        mask = mask.expand(n, -1)
        token, total = torch.full((n,), self.index[CLS]), torch.zeros(n)
        with torch.no_grad():
            for j in range(longest):
                logits, cache, mask = self.model.step(token, j, cache, mask)
                logp = torch.log_softmax(logits, -1).gather(1, targets[:, j:j + 1])[:, 0]
                total += torch.where(alive[:, j], logp, torch.zeros(n))
                token = targets[:, j]
        return dict(zip(labels, total.tolist()))

    def see(self, image) -> tuple[torch.Tensor, torch.Tensor]:
        """(H, W, 3) uint8 -> the model's image tokens (HiVLM.see), to share between the prefixes of one frame."""
        with torch.no_grad():
            return self.model.see(image_tensor(image, self.cfg.image_size))

    def prefill(self, image, turns: list, state=None, image_tokens=None):
        """The prefix of one decision (decide's arguments) run once: (KV cache, mask (1, P), scene (1, K)).
        ``image_tokens``: ``see(image)``, when the frame has been encoded already."""
        item = encode_turns(turns, self.cfg)
        batch = {"image_tokens": self.see(image) if image_tokens is None else image_tokens, "ctx": item["ctx"][None],
                 "ctx_role": item["ctx_role"][None], "ctx_age": item["ctx_age"][None],
                 "ctx_pos": item["ctx_pos"][None], "ctx_mask": torch.ones(1, len(item["ctx"]), dtype=torch.bool)}
        joints = robot_state(state, self.cfg.state_dim) if self.cfg.state_dim else None
        if joints is not None:
            batch["state"] = joints[None]
        return self.model.prefill(batch, with_scene=True)

    def _trie(self, labels: list) -> PhraseTrie:
        """The trie of these skill labels (cached); every skill's where none is writable."""
        labels = tuple(labels)
        if labels not in self._tries:
            if len(self._tries) > 256:
                self._tries.clear()
            try:
                self._tries[labels] = PhraseTrie(list(labels), self.index)
            except ValueError:  # nothing writable is afforded: every skill
                self._tries[labels] = self.trie
        return self._tries[labels]
