"""High-level training end to end on a real demo episode: the joint state reaches the model, the
checkpoint decides with it, and a warm start keeps the answer vocabulary (and grows it)."""

from __future__ import annotations

import json

import pytest

from hirobot_high import train
from hirobot_high.data import frame_state
from hirobot_high.policy import HighLevelRunner

SMALL = {"d_model": 64, "n_heads": 4, "layers": 2, "image_size": 32, "image_grid": 2, "warmup_steps": 2}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from hirobot_sim.episodes import record_episode

    root = tmp_path_factory.mktemp("demos")
    assert record_episode("table_bussing", 3, root)["success"]
    return root


def config(path) -> dict:
    return json.loads((path / "config.json").read_text())


def test_training_samples_carry_the_joint_state_of_their_frame(demos):
    import numpy as np

    from hirobot_high.configuration_hi_vlm import HiVLMConfig
    from hirobot_high.data import Conversations, demo_conversations
    from hirobot_high.pgen import Generator
    from hirobot_sim.episodes import DemoDataset

    examples, frames, _, states, _ = demo_conversations(demos, ["table_bussing"], 32, Generator(seed=0))
    ep = DemoDataset(demos).episode(0)
    data = Conversations(examples, frames, HiVLMConfig(vocab=(0, 100, 101, 102), state_dim=17, **SMALL), states=states)
    for i in (0, len(data) // 2, len(data) - 1):
        item, ex = data[i], examples[i]
        assert item["state_known"]
        assert np.array_equal(item["state"][:7].numpy(), ep.state[ep.image_steps[ex.frame]]) and not item["state"][7:].any()
    grips = {round(float(data[i]["state"][6]), 1) for i in range(len(data))}
    assert min(grips) < 0.1 and max(grips) > 0.5  # frames with the gripper open and closed on an object


def test_a_pick_in_the_history_is_as_often_still_under_way_as_done(demos):
    """The node's history holds a command from the moment it is sent: a pick last in it may be under
    way (go on with it) or done (put the object away); only the image and the gripper tell."""
    from hirobot_high.data import build_examples
    from hirobot_high.pgen import Generator
    from hirobot_sim.episodes import DemoDataset

    ep = DemoDataset(demos).episode(0)
    after_pick = {"continued": 0, "put": 0}
    for ex in build_examples([ep], Generator(seed=1), seed=1, per_segment=8):
        commands = [text for who, text in ex.turns if who == "command"]
        if ex.response == "none" and commands and commands[-1].startswith("pick up"):
            assert ex.command in ex.acceptable
            if ex.command == commands[-1]:
                after_pick["continued"] += 1
                assert ex.command not in ex.done  # under way: the demo's frame is inside that pick
            elif ex.command.startswith("put "):
                after_pick["put"] += 1
    assert min(after_pick.values()) >= 3, after_pick


def test_training_histories_hold_missed_picks_and_the_labels_follow_the_state(demos):
    """The closed loop's history holds picks that missed: some training conversations do too (a pick,
    maybe its put, of an object the frame still shows), labelled by the state; evaluation's never."""
    import collections

    from hirobot_high.data import build_examples
    from hirobot_high.intent import acceptable_commands
    from hirobot_high.pgen import Generator
    from hirobot_sim.episodes import DemoDataset
    from hirobot_sim.scene import sample_layout

    ep = DemoDataset(demos).episode(0)
    layout = sample_layout(ep.domain, ep.seed)

    def missed(ex):  # picks and puts in the history beyond those done (and the one under way, last)
        issued = collections.Counter(text for who, text in ex.turns if who == "command" and text != "go back to home position")
        return issued - collections.Counter(ex.done + [ex.command])

    train = build_examples([ep], Generator(seed=2), seed=2, per_segment=4)
    with_miss = [ex for ex in train if missed(ex)]
    assert 0.1 * len(train) < len(with_miss) < 0.4 * len(train)
    for ex in with_miss:
        assert ex.acceptable == acceptable_commands(layout, ex.intent, ex.done)
        assert all(c.startswith(("pick up", "put ")) for c in missed(ex))
        assert not set(missed(ex)) & set(ex.done)  # the missed object is still there
    assert not any(missed(ex) for ex in build_examples([ep], Generator(seed=2), evaluation=True, seed=2, per_segment=4))


def test_a_skill_is_done_from_the_step_the_scorer_counts_it_in_every_domain():
    """The demos label a skill until its motion ends (the lift, the back-off, the last centimetres of
    a drive); the closed loop's state reader counts it done at the grasp, the release, the arrival.
    The high level's labels follow the scorer: done_step lands within a step of it for each pick, put
    and drive of the expert's task in all three domains."""
    import types

    import numpy as np

    from hirobot_high.closed_loop import done_from_world
    from hirobot_high.data import done_step, planned_segments
    from hirobot_sim.expert import run_task
    from hirobot_sim.tasks import make_task, tasks_for
    from hirobot_sim.world import World

    kinds = set()
    for domain in ("table_bussing", "sandwich", "grocery"):
        world = World(domain, 1000, render=False)
        spec = make_task(world.layout, tasks_for(world.layout)[0])
        rows, reached = [], set()
        run_task(world, spec, rng=np.random.default_rng(0), primitive_prob=0.0,
                 on_step=lambda a, label: rows.append((label, world.state(), done_from_world(world, reached))))
        segments = []
        for k, (label, _, _) in enumerate(rows):
            if segments and segments[-1]["label"] == label:
                segments[-1]["end"] = k + 1
            else:
                segments.append({"label": label, "start": k, "end": k + 1})
        ep = types.SimpleNamespace(domain=domain, seed=1000, task=spec, segments=segments,
                                   state=np.stack([state for _, state, _ in rows]))
        for layout, seg, done, step in planned_segments(ep):
            counted = next((k for k in range(seg["start"], len(rows))
                            if rows[k][2].count(seg["label"]) > done.count(seg["label"])), None)
            if step[1] == "home":
                assert done_step(ep, seg, step, layout) is None and counted is None
                continue
            assert seg["start"] < counted < seg["end"] - 10, (domain, seg, counted)  # before the motion ends
            finished = done_step(ep, seg, step, layout)
            assert abs(finished - counted) <= 2, (domain, seg, finished, counted)
            kinds.add(step[1])
    assert kinds == {"pick", "place", "drive"}


def test_frames_after_a_skill_is_done_ask_for_the_next_command(demos):
    import random

    from hirobot_high.data import done_step, moments, planned_segments
    from hirobot_sim.episodes import DemoDataset

    ep = DemoDataset(demos).episode(0)
    finished = {seg["label"]: done_step(ep, seg, step, layout) for layout, seg, _, step in planned_segments(ep)}
    seen = {"under way": 0, "done": 0}
    for frame, done, ongoing in moments(ep, random.Random(0), per_segment=50):
        step = int(ep.image_steps[frame])
        seg = next(s for s in ep.segments if s["start"] <= step <= s["end"])
        if finished.get(seg["label"]) is None:
            continue
        if step > finished[seg["label"]]:
            assert ongoing is None and done[-1] == seg["label"]
            seen["done"] += 1
        else:
            assert ongoing == seg["label"] and seg["label"] not in done
            if seg["label"].startswith("put "):
                assert ep.state[step, 6] >= 0.5  # still holding it
            seen["under way"] += 1
    assert min(seen.values()) >= len(finished), seen


def test_trains_with_the_joint_state_and_warm_starts_on_a_grown_vocabulary(demos, tmp_path):
    from hirobot_sim.episodes import DemoDataset

    common = ["--demos", str(demos), "--domains", "table_bussing", "--batch-size", "4", "--log-every", "1"]
    first = tmp_path / "first"
    assert train.main(common + ["--out", str(first), "--steps", "3", "--affordance-domains", "table_bussing", "--no-synthetic",
                                "--config", json.dumps({**SMALL, "state_dim": 17, "state_dropout": 0.5})]) == 0
    saved = config(first)
    assert saved["config"]["state_dim"] == 17 and saved["meta"]["affordance_domains"] == ["table_bussing"]
    ep = DemoDataset(demos).episode(0)
    runner = HighLevelRunner(first, "table_bussing")
    state = frame_state(ep, 10)
    assert state.shape == (7,)  # one arm: six joints and the gripper, padded to 17 inside
    for s in (state, None):
        assert runner.decide(ep.images["front"][10], [["user", "clean up the table"]], state=s).command in runner.skills
    # --init on data that says more (p_gen's answers): the warm start's vocabulary comes first, the
    # tokens it lacks after it, and its weights load
    second = tmp_path / "second"
    assert train.main(common + ["--out", str(second), "--steps", "2", "--init", str(first),
                                "--config", json.dumps({**SMALL, "state_dim": 17})]) == 0
    grown = config(second)["config"]["vocab"]
    assert grown[:len(saved["config"]["vocab"])] == saved["config"]["vocab"] and len(grown) > len(saved["config"]["vocab"])
    assert (first / "train_log.csv").read_text().count("\n") >= 3


def test_synthetic_ia_reports_follow_ups_and_words_answered_earlier_apart(demos):
    from hirobot_high.evaluate import evaluate_synthetic, make_policy

    report = evaluate_synthetic(make_policy("zero_shot", None, "table_bussing"), demos, "table_bussing", episodes=1)
    assert report["follow_up_n"] > 0 and report["answered_earlier_n"] > 0
    assert report["follow_up_n"] + report["answered_earlier_n"] < report["n"]
    for key in ("ia", "follow_up", "answered_earlier"):
        assert 0.0 <= report[key] <= 1.0
    per = report["per_scenario"]
    right = sum(per[s] * report["per_scenario_n"][s] for s in per)
    assert abs(right - report["ia"] * report["n"]) < 0.01 * report["n"]
    replies = report["replies"]
    assert replies["none"]["n"] > 0 and {"confirmation", "clarification"} <= set(replies)
    assert sum(r["n"] for r in replies.values()) == report["n"]


def test_replies_are_scored_on_their_words():
    from hirobot_high.evaluate import reply_scores

    rows = [{"response": "confirmation", "utterance": "Ok, I'll leave the bowl.", "reply": "Ok, I'll leave the bowl."},
            {"response": "error_handling", "utterance": "Sorry, the spoon",
             "reply": "Sorry, the spoon is not trash. I'll put it in the bussing box."},
            {"response": "none", "utterance": "", "reply": ""},
            {"response": "none", "utterance": "Ok.", "reply": ""}]
    scores = reply_scores(rows)
    assert scores["confirmation"] == {"n": 1, "exact": 1.0, "word_f1": 1.0}
    assert scores["error_handling"]["exact"] == 0.0 and 0.3 < scores["error_handling"]["word_f1"] < 0.5  # 2 * 3 shared / (3 + 14) words
    assert scores["none"] == {"n": 2, "spoke": 0.5}
