"""Instruction accuracy (IA) of a high level: is its command consistent with the user's words and the
state, as the task oracle judges it (intent.acceptable_commands)?

Two test sets, both on held-out demo episodes (seeds 1000+, layouts never trained on):
  synthetic    p_gen conversations in the held-out phrasing family ("casual"), at held-out demo frames
               (reported apart too: a second interjection on an answered one; words answered some
               commands back)
  handwritten  tests/data/handwritten_interactions.jsonl: 129 prompts and interjections written by
               hand, unlike the generator's templates; the conversation is played turn by turn with
               the policy's own answers, as the node would: the prompt answered at the episode's
               start, the commands done since in the history, then each later interjection.

  python -m hirobot_high.evaluate --checkpoint checkpoints/high --demos demos_heldout [--method zero_shot]
"""

from __future__ import annotations

import argparse
import collections
import json
import pathlib
import re
import sys

import numpy as np

from hirobot_sim.episodes import DemoDataset
from hirobot_sim.scene import DOMAINS, sample_layout

from .configuration_hi_vlm import OVERVIEW_CAMERA
from .data import MARGIN_STEPS, build_examples, domain_skills, frame_state, planned_segments
from .intent import acceptable_commands, held_object
from .pgen import Generator

HANDWRITTEN = pathlib.Path(__file__).resolve().parents[3] / "tests" / "data" / "handwritten_interactions.jsonl"


def make_policy(method: str, checkpoint: str | None, domain: str, affordances: bool = True,
                affordance_threshold: float = 0.5, constrain_utterances: bool = True, put_last: bool = True,
                keep_word: bool = True, grip_gate: bool = True, drive_gate: bool = True, look: str | None = None,
                place_gate: bool = True):
    if method == "zero_shot":
        from .baselines import ZeroShotHighLevel
        return ZeroShotHighLevel(domain_skills(domain))
    from .policy import HighLevelRunner
    return HighLevelRunner(checkpoint, domain, affordances=affordances, affordance_threshold=affordance_threshold,
                           constrain_utterances=constrain_utterances, put_last=put_last, keep_word=keep_word,
                           grip_gate=grip_gate, drive_gate=drive_gate, look=look, place_gate=place_gate)


def look_as_arrived(policy, ep, domain: str, frame: int, done=(), gripper_feedback: bool = True) -> None:
    """What the policy's look (if any) has seen by demo ``frame``, as the runner takes it: the look at the
    first frame where the base stood at the look's stop, if that came by then, else nothing; and once
    the base has left the stop, the puts of ``done`` confirmed at the last frame there (the demos leave
    it with the gripper empty; without the gripper's reading the runner confirms nothing)."""
    look = getattr(policy, "look", None)
    if look is None:
        return
    from hirobot_sim.expert import DRIVE_STOPS, pose_at

    look.seen = None
    stop = DRIVE_STOPS[look.spec.drive]
    there = [f for f in range(frame + 1) if pose_at(frame_state(ep, f)[-3:], stop)]
    images = ep.images[OVERVIEW_CAMERA[domain]]
    if there:
        look.observe(images[there[0]])
    if there and there[-1] < frame and gripper_feedback and list(done):
        look.update(images[there[-1]], list(done), frame_state(ep, there[-1]), holding=False)


def frame_in(ep, segment) -> int:
    """The camera frame in the middle of a skill segment."""
    lo, hi = segment["start"] + MARGIN_STEPS, max(segment["start"] + MARGIN_STEPS, segment["end"] - MARGIN_STEPS)
    return min((lo + hi) // 2 // 5, len(ep.image_steps) - 1)


def _words(text: str) -> list[str]:
    return re.sub(r"[^a-z0-9' ]", " ", text.lower().replace("'", " '")).split()


def reply_scores(rows: list) -> dict:
    """How the robot's utterances match p_gen's replies, per response type: exact (same words,
    case and punctuation aside) and word F1 where one was due; where none was, how often it spoke."""
    out = {}
    for kind in sorted({r["response"] for r in rows}):
        group = [r for r in rows if r["response"] == kind]
        if kind == "none":
            out[kind] = {"n": len(group), "spoke": round(float(np.mean([bool(r["utterance"]) for r in group])), 3)}
            continue
        exact, f1 = [], []
        for r in group:
            said, due = _words(r["utterance"]), _words(r["reply"])
            common = sum((collections.Counter(said) & collections.Counter(due)).values())
            exact.append(said == due)
            f1.append(2 * common / (len(said) + len(due)) if said or due else 1.0)
        out[kind] = {"n": len(group), "exact": round(float(np.mean(exact)), 3), "word_f1": round(float(np.mean(f1)), 3)}
    return out


def _tally(rows: list) -> dict:
    per = collections.defaultdict(lambda: [0, 0])
    for r in rows:
        per[r["scenario"]][0] += r["correct"]
        per[r["scenario"]][1] += 1
    def share(subset):
        return (round(sum(subset) / len(subset), 3) if subset else None), len(subset)

    # a second interjection on top of an answered first; words answered some commands back
    follow_up, follow_up_n = share([r["correct"] for r in rows if r.get("follows")])
    since, since_n = share([r["correct"] for r in rows if r.get("since")])
    return {"ia": sum(r["correct"] for r in rows) / max(len(rows), 1), "n": len(rows),
            "per_scenario": {k: round(v[0] / v[1], 3) for k, v in sorted(per.items())},
            "per_scenario_n": {k: v[1] for k, v in sorted(per.items())},
            "follow_up": follow_up, "follow_up_n": follow_up_n, "answered_earlier": since, "answered_earlier_n": since_n}


def gripper_reading(layout, done: list, gripper_feedback: bool) -> bool | None:
    """What the gripper's object detection says at a demo moment with ``done`` carried out (the demo's
    frames near a grasp or a release are not used, data.MARGIN_STEPS); None without it."""
    return held_object(layout, done) is not None if gripper_feedback else None


def evaluate_synthetic(policy, demos, domain: str, episodes: int = 20, seed: int = 7, gripper_feedback: bool = True) -> dict:
    ds = DemoDataset(demos, domain=domain)
    rows = []
    for i in range(min(episodes, len(ds))):
        ep = ds.episode(i)
        layout = sample_layout(domain, ep.seed)
        images = ep.images[OVERVIEW_CAMERA[domain]]
        for ex in build_examples([ep], Generator(seed=seed + i), evaluation=True, per_segment=1, seed=seed + i):
            look_as_arrived(policy, ep, domain, ex.frame, ex.done, gripper_feedback)
            d = policy.decide(images[ex.frame], ex.turns, state=frame_state(ep, ex.frame),
                              holding=gripper_reading(layout, ex.done, gripper_feedback))
            rows.append({"scenario": ex.scenario, "follows": ex.follows, "since": ex.since,
                         "correct": d.command in ex.acceptable, "said": ex.turns[-1][1],
                         "command": d.command, "expected": ex.acceptable, "utterance": d.utterance,
                         "response": ex.response, "reply": ex.utterance, "episode": ep.name, "frame": ex.frame})
    return {**_tally(rows), "replies": reply_scores(rows), "failures": [r for r in rows if not r["correct"]][:20]}


def evaluate_handwritten(policy, demos, domain: str, path=HANDWRITTEN, gripper_feedback: bool = True) -> dict:
    ds = DemoDataset(demos, domain=domain)
    by_seed = {int(p.name.rsplit("_", 1)[1]): i for i, p in enumerate(ds.paths)}
    rows = []
    for line in pathlib.Path(path).read_text().splitlines():
        item = json.loads(line)
        if item["domain"] != domain:
            continue
        if item["seed"] not in by_seed:
            raise FileNotFoundError(f"held-out episode {domain} seed {item['seed']} is not in {demos}: "
                                    f"generate it with `hirobot demos generate --domain {domain} --first-seed 1000`")
        ep = ds.episode(by_seed[item["seed"]])
        layout = sample_layout(domain, ep.seed)
        segs = [seg for _, seg, _, _ in planned_segments(ep)]
        k = min(item["done"], len(segs) - 1)
        done = [s["label"] for s in segs[:k]]
        frames = ep.images[OVERVIEW_CAMERA[domain]]
        start, now = frame_in(ep, segs[0]), frame_in(ep, segs[k])
        # the prompt is answered at the start; k commands later the node reruns with them in its history
        turns = [["user", item["said"][0]]]
        d = policy.decide(frames[start], turns, state=frame_state(ep, start),
                          holding=gripper_reading(layout, [], gripper_feedback))
        look_as_arrived(policy, ep, domain, now, done, gripper_feedback)
        holding = gripper_reading(layout, done, gripper_feedback)
        if d.utterance:
            turns.append(["robot", d.utterance])
        turns += [["command", c] for c in done]
        if done and len(item["said"]) == 1:
            d = policy.decide(frames[now], turns, state=frame_state(ep, now), holding=holding)
        for words in item["said"][1:]:
            turns.append(["user", words])
            d = policy.decide(frames[now], turns, state=frame_state(ep, now), holding=holding)
            if d.utterance:
                turns.append(["robot", d.utterance])
            turns.append(["command", d.command])
        ok = acceptable_commands(layout, item["intent"], done)
        rows.append({"scenario": item["scenario"], "follows": item.get("follows", ""), "correct": d.command in ok,
                     "said": item["said"],
                     "command": d.command, "expected": ok, "utterance": d.utterance})
    return {**_tally(rows), "failures": [r for r in rows if not r["correct"]][:20]}


def evaluate_grounding(scene_logits, labels, demos, domain: str, size: int, episodes: int = 20, every: int = 5) -> dict:
    """How well a grounding head sees held-out demo frames: per label of this domain, is the object
    still to be picked (AUC, accuracy and F1 of "there" at 0.5). ``scene_logits``: (B, 3, S, S) images
    in [0, 1] -> (B, K) logits over ``labels``."""
    import torch

    from .data import domain_pick_labels, image_tensor, scene_targets
    from .vision_pretrain import detection_scores

    labels = list(labels)
    mine = [i for i, label in enumerate(labels) if label in domain_pick_labels(domain)]
    ds = DemoDataset(demos, domain=domain)
    scores, truth, n_frames = [], [], 0
    for i in range(min(episodes, len(ds))):
        ep = ds.episode(i)
        images = ep.images[OVERVIEW_CAMERA[domain]]
        for f, (target, weight) in list(scene_targets(ep, labels).items())[::every]:
            with torch.no_grad():
                p = scene_logits(image_tensor(images[f], size))[0].sigmoid().numpy()
            seen = [j for j in mine if weight[j] > 0]
            scores.append(p[seen])
            truth.append(target[seen] > 0.5)
            n_frames += 1
    scored = detection_scores(np.concatenate(scores), np.concatenate(truth))
    return {"frames": n_frames, **{f"still_to_pick_{name}": value for name, value in scored.items()}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint")
    ap.add_argument("--method", default="vlm", choices=["vlm", "zero_shot"])
    ap.add_argument("--demos", required=True, help="held-out demo episodes (seeds 1000+)")
    ap.add_argument("--domains", default=",".join(DOMAINS))
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--no-affordances", action="store_true",
                    help="ablation: decode any skill, not only those the grounding head sees as possible")
    ap.add_argument("--affordance-threshold", type=float, default=0.5)
    ap.add_argument("--free-utterances", action="store_true",
                    help="ablation: decode the utterance as free text, not inside p_gen's replies")
    ap.add_argument("--no-gripper-feedback", action="store_true",
                    help="decide without the gripper's object detection (the put gate reads the head)")
    ap.add_argument("--history-as-sent", action="store_true",
                    help="ablation: a put still under way when the user spoke stays before their words, in the "
                         "order it was sent (policy.put_under_way_last)")
    ap.add_argument("--no-keep-word", action="store_true",
                    help="ablation: the robot may pick what it has said it will leave (policy.word_rules_out)")
    ap.add_argument("--no-grip-gate", action="store_true",
                    help="ablation: picks and puts whatever the gripper holds (policy.gripper_allows; bussing's put "
                         "gate still reads it)")
    ap.add_argument("--no-drive-gate", action="store_true",
                    help="ablation: picks and puts while a drive is under way (policy.drive_allows)")
    ap.add_argument("--no-place-gate", action="store_true",
                    help="ablation: the basket's skills away from the checkout table too (policy.place_allows)")
    ap.add_argument("--no-look", action="store_true",
                    help="ablation: no look at the grocery shelf on arrival (look.py)")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    from .closed_loop import look_checkpoint

    report = {}
    for domain in args.domains.split(","):
        look = None if args.no_look else look_checkpoint(domain)
        policy = make_policy(args.method, args.checkpoint, domain, affordances=not args.no_affordances,
                             affordance_threshold=args.affordance_threshold,
                             constrain_utterances=not args.free_utterances, put_last=not args.history_as_sent,
                             keep_word=not args.no_keep_word, grip_gate=not args.no_grip_gate,
                             drive_gate=not args.no_drive_gate, look=look, place_gate=not args.no_place_gate)
        grip = not args.no_gripper_feedback
        report[domain] = {"synthetic": evaluate_synthetic(policy, args.demos, domain, args.episodes, gripper_feedback=grip),
                          "handwritten": evaluate_handwritten(policy, args.demos, domain, gripper_feedback=grip)}
        for name, r in report[domain].items():
            print(f"{domain:14s} {name:12s} IA {r['ia']:.3f} (n={r['n']})  {r['per_scenario']}  "
                  f"follow-ups {r['follow_up']} (n={r['follow_up_n']})  "
                  f"answered earlier {r['answered_earlier']} (n={r['answered_earlier_n']})", file=sys.stderr)
        print(f"{domain:14s} replies      {report[domain]['synthetic']['replies']}", file=sys.stderr)
        model = getattr(policy, "model", None)
        if getattr(model, "scene_head", None) is not None:
            report[domain]["grounding"] = evaluate_grounding(lambda x: model.scene_logits(model.see(x)[1]),
                                                             model.cfg.scene_labels, args.demos, domain,
                                                             model.cfg.image_size, args.episodes)
            print(f"{domain:14s} grounding    {report[domain]['grounding']}", file=sys.stderr)
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
