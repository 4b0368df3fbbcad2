"""The high level's own closed-loop decisions, labelled by the task oracle, to train on (DAgger).

p_gen writes conversations over demo frames, where every command in the history had worked and the
robot was where the expert left it. In the closed loop the history holds the high level's own
commands, missed picks and wrong ones included, and the arm is wherever the low level left it: the
shipped model kept a wrong pick once it had issued it, and asked for what it had been told to leave
once that was a few commands back (README). Hand-written p_gen rules for those histories
(``failed_attempt``, ``ruled_out_pick``) were measured no better in the closed loop. This collects the
real ones instead: whole episodes of the hierarchy (``closed_loop.run_episode``) on *training* seeds
(0-299; the evaluation's are 1000+), the prompt and interjections drawn from p_gen's trained phrasing
families at random times, from the state when they are due. Every high-level decision is kept with
its overview image, joint state and the turns it saw; its label is the oracle's for the words and the
state read from the simulator: the model's own command where that was acceptable, else the oracle's
first, and as the reply the one p_gen gives to words just said (nothing otherwise: answered words are
not answered twice).

  python -m hirobot_high.rollouts --domain table_bussing --seeds 0 160 --out rollouts --workers 2
  python -m hirobot_high.train --demos demos --rollouts rollouts ... --init checkpoints/high

One file pair per episode (``<domain>_<seed>.json`` / ``.npz``), written whole: a stopped run resumes.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import pathlib
import random
import sys
import time
import zipfile

import numpy as np

from .configuration_hi_vlm import HiVLMConfig
from .data import chw_frame
from .intent import IntentError
from .pgen import CONTINUE, CONTINUE_REPLY, Example, Generator, confirm_prompt, scenario_of_prompt

# what may come at a random time: pgen.INTERJECTIONS less "continue" (it answers a pause: resume below)
# and "constraint" (sandwich only)
DRAWN = ("negative", "addition", "stop", "pause", "unclear", "correction")


def draw_scenario(domain: str, layout, rng: random.Random, max_seconds: float):
    """(scenario for closed_loop.run_episode, replies): a prompt from p_gen's trained families and one or
    two interjections at random times, each drawn when due. ``replies`` maps a user turn's words to what
    p_gen answers them with and to its scenario and response type."""
    gen = Generator(seed=rng.randrange(2**31))
    base = rng.choice(gen.prompts(layout, []))
    _, prompt = gen.prompt_words(layout, base)
    replies = {prompt: (confirm_prompt(base), scenario_of_prompt(domain, base), "confirmation")}
    kinds = DRAWN + (("constraint",) if domain == "sandwich" else ())

    def make(kind, done, intent, turns):
        try:
            made = gen.interjection(kind, layout, done, intent, turns)
        except IntentError:  # words that cannot apply now (nothing left to exclude after "that's all")
            return None
        if made is None:
            return None
        _, words, new_intent, scenario, response, reply, _ = made
        if kind == "correction":  # "that's not trash": only where the dish in the gripper was asked for
            if intent["base"] != "only_trash":
                return None
            new_intent = {"base": intent["base"], "ops": intent["ops"] + [["correct_held"]]}
        replies[words] = (reply, scenario, response)
        return words, new_intent["ops"][len(intent["ops"]):]

    def due(kind):
        def draw(done, intent, turns):  # the kind drawn, else one that fits the moment
            others = [k for k in kinds if k not in (kind, "pause")]
            for k in [kind] + rng.sample(others, len(others)):
                made = make(k, done, intent, turns)
                if made is not None:
                    return made
            return None
        return draw

    def resume(done, intent, turns):
        if not intent["ops"] or intent["ops"][-1] != ["pause"]:
            return None
        _, words = gen.say(CONTINUE, False)
        replies[words] = (CONTINUE_REPLY, "continue", "confirmation")
        return words, [["resume"]]

    events = []
    for _ in range(rng.choice((1, 1, 2))):
        kind, at = rng.choice(kinds), round(rng.uniform(2.0, max_seconds * 0.6), 1)
        events.append((at, due(kind), None))
        if kind == "pause":
            events.append((round(at + rng.uniform(2.0, 6.0), 1), resume, None))
    events.sort(key=lambda e: e[0])
    return {"name": "rollout", "prompt": prompt, "base": base, "events": events}, replies


def collect_episode(domain: str, seed: int, out: str, max_seconds: float, image_size: int) -> int:
    """Run one training-seed episode of the hierarchy and write its labelled decisions; their count."""
    from hirobot_sim.scene import sample_layout

    from . import closed_loop

    rng = random.Random(seed)
    layout = sample_layout(domain, seed)
    scenario, replies = draw_scenario(domain, layout, rng, max_seconds)
    examples, images, states = [], [], []

    def on_decision(image, state, turns, intent, done, ok, decision, triggered):
        words = turns[-1][1] if turns[-1][0] == "user" else None
        reply, kind, response = replies.get(words, ("", "", "none")) if triggered and words is not None else ("", "", "none")
        command = decision.command if decision.command in ok else ok[0]
        examples.append(Example(domain, seed, turns, command, reply, kind or "rollout", response, "plain",
                                intent, list(done), episode=f"rollout_{domain}_{seed:05d}", frame=len(examples),
                                acceptable=list(ok)))
        images.append(chw_frame(image, image_size))
        states.append(np.asarray(state, np.float32))

    row = closed_loop.run_episode(domain, "hi_robot", "rollout", seed, max_seconds, scenario=scenario,
                                  on_decision=on_decision)
    path = pathlib.Path(out) / f"{domain}_{seed:05d}"
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    np.savez_compressed(f"{tmp}.npz", images=np.stack(images), states=np.stack(states))
    meta = {"domain": domain, "seed": seed, "ia": row["ia"], "progress": row["progress"],
            "model_commands": [p["command"] for p in row["predictions"]], "examples": [ex.to_dict() for ex in examples]}
    pathlib.Path(f"{tmp}.json").write_text(json.dumps(meta))
    os.replace(f"{tmp}.npz", f"{path}.npz")   # the .json last: it marks the episode as collected
    os.replace(f"{tmp}.json", f"{path}.json")
    return len(examples)


def _job(args):
    import torch
    torch.set_num_threads(1)
    try:
        return args[1], collect_episode(*args), None
    except Exception as exc:  # noqa: BLE001 - one failed episode is reported, the rest go on
        return args[1], 0, f"{type(exc).__name__}: {exc}"


def load_rollouts(folder, size: int) -> tuple[list, dict, dict]:
    """(examples, frames, states) of a rollout folder, keyed like data.demo_conversations' ones."""
    examples, frames, states = [], {}, {}
    for meta_path in sorted(pathlib.Path(folder).glob("*.json")):
        try:
            meta = json.loads(meta_path.read_text())
            with np.load(meta_path.with_suffix(".npz")) as arrays:
                imgs, sts = arrays["images"], arrays["states"]
            episode = [Example(**d) for d in meta["examples"]]
            if len(imgs) != len(episode) or len(sts) != len(episode):
                raise ValueError(f"{len(episode)} decisions but {len(imgs)} images and {len(sts)} states")
        except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{meta_path}: not a collected rollout episode ({exc}); delete it and its .npz "
                             "and run hirobot_high.rollouts again to collect it anew") from None
        for ex in episode:
            img = imgs[ex.frame]
            frames[(ex.episode, ex.frame)] = img if img.shape[1] == size else chw_frame(img.transpose(1, 2, 0), size)
            states[(ex.episode, ex.frame)] = sts[ex.frame]
            examples.append(ex)
    return examples, frames, states


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--domain", default="table_bussing")
    ap.add_argument("--seeds", type=int, nargs=2, default=[0, 160], metavar=("FIRST", "END"),
                    help="training seeds FIRST..END-1 (the evaluation's are 1000+)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seconds", type=float, default=45.0, help="simulated seconds per episode")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                    help="roll out this checkpoint in place of checkpoints/NAME (as hirobot eval's)")
    args = ap.parse_args(argv)
    if args.seeds[1] > 1000:
        ap.error("--seeds must stay below 1000: the evaluation's held-out seeds start there")
    from . import closed_loop
    try:
        replaced = closed_loop.parse_checkpoints(args.checkpoint)
    except ValueError as exc:
        ap.error(str(exc))
    closed_loop.use_checkpoints(replaced)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    size = HiVLMConfig.image_size
    high_config = pathlib.Path(closed_loop.checkpoint_path("high")) / "config.json"
    if high_config.is_file():  # the frames are stored at the size the model reads them
        size = json.loads(high_config.read_text())["config"].get("image_size", size)
    seeds = [s for s in range(*args.seeds) if not (out / f"{args.domain}_{s:05d}.json").is_file()]
    print(f"{len(seeds)} episodes to roll out ({args.seeds[1] - args.seeds[0] - len(seeds)} already in {out})",
          file=sys.stderr)
    jobs = [(args.domain, s, str(out), args.seconds, size) for s in seeds]
    t0, total = time.monotonic(), 0
    with multiprocessing.get_context("spawn").Pool(max(1, args.workers), closed_loop.use_checkpoints, (replaced,)) as pool:
        for i, (seed, n, error) in enumerate(pool.imap_unordered(_job, jobs), 1):
            total += n
            rate = i / (time.monotonic() - t0)
            print(f"[{i}/{len(jobs)}] seed {seed}: {error or f'{n} decisions'}  eta {(len(jobs) - i) / rate / 60:.0f} min",
                  file=sys.stderr, flush=True)
    print(f"{total} decisions in {len(jobs)} episodes", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
