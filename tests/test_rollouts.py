"""DAgger for the high level: real closed-loop episodes (the shipped models, MuJoCo) on a training seed,
every decision labelled by the task oracle, stored, loaded and trained on."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hirobot_high import rollouts, train
from hirobot_high.intent import acceptable_commands
from hirobot_high.pgen import Example
from hirobot_sim.scene import sample_layout

SMALL = {"d_model": 64, "n_heads": 4, "layers": 2, "image_size": 32, "image_grid": 2, "warmup_steps": 2}


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("rollouts")
    assert rollouts.main(["--domain", "table_bussing", "--seeds", "7", "8", "--seconds", "8", "--workers", "1",
                          "--out", str(out)]) == 0
    return out


def test_every_decision_is_labelled_by_the_oracle_and_keeps_the_models_own_right_choices(collected):
    meta = json.loads((collected / "table_bussing_00007.json").read_text())
    examples = [Example(**d) for d in meta["examples"]]
    assert len(examples) == len(meta["model_commands"]) >= 8  # one per high-level decision, 1 Hz and on words
    layout = sample_layout("table_bussing", 7)
    for ex, said in zip(examples, meta["model_commands"]):
        assert ex.acceptable == acceptable_commands(layout, ex.intent, ex.done)
        assert ex.command == (said if said in ex.acceptable else ex.acceptable[0])
    # the prompt is answered at once, words just said are answered once, and nothing else is answered
    first = examples[0]
    assert first.turns == [first.turns[0]] and first.turns[0][0] == "user" and first.utterance
    seen_user_turns = 1
    for ex in examples[1:]:
        users = sum(role == "user" for role, _ in ex.turns)
        fresh = ex.turns[-1][0] == "user" and users > seen_user_turns
        assert bool(ex.utterance) == fresh, (ex.turns[-2:], ex.utterance)
        seen_user_turns = users
    assert seen_user_turns >= 2  # an interjection was drawn and said within the 8 s


def test_collected_episodes_load_for_training_and_a_rerun_has_nothing_left(collected, tmp_path):
    examples, frames, states = rollouts.load_rollouts(collected, 32)
    assert examples and len(frames) == len(states) == len(examples)
    image = frames[(examples[0].episode, examples[0].frame)]
    assert image.shape == (3, 32, 32) and image.dtype == np.uint8 and image.std() > 5
    assert states[(examples[0].episode, examples[0].frame)].shape == (7,)
    before = sorted(p.name for p in collected.iterdir())
    assert rollouts.main(["--seeds", "7", "8", "--out", str(collected), "--workers", "1"]) == 0
    assert sorted(p.name for p in collected.iterdir()) == before
    with pytest.raises(SystemExit):  # the evaluation's held-out seeds are never trained on
        rollouts.main(["--seeds", "990", "1001", "--out", str(tmp_path)])
    broken = tmp_path / "broken"
    broken.mkdir()
    for path in collected.iterdir():
        (broken / path.name).write_bytes(path.read_bytes()[: 200 if path.suffix == ".npz" else None])
    with pytest.raises(ValueError, match="not a collected rollout episode"):
        rollouts.load_rollouts(broken, 32)


def test_training_takes_the_rollouts_beside_the_demos(collected, tmp_path):
    from hirobot_sim.episodes import record_episode

    demos = tmp_path / "demos"
    assert record_episode("table_bussing", 3, demos)["success"]
    out = tmp_path / "high"
    assert train.main(["--demos", str(demos), "--domains", "table_bussing", "--batch-size", "4", "--steps", "2",
                       "--rollouts", str(collected), "--rollout-repeat", "2", "--out", str(out),
                       "--config", json.dumps(SMALL)]) == 0
    meta = json.loads((out / "config.json").read_text())["meta"]
    n = len(json.loads((collected / "table_bussing_00007.json").read_text())["examples"])
    assert meta["rollout_decisions"] == n
    assert train.main(["--demos", str(demos), "--domains", "table_bussing", "--steps", "1", "--out", str(tmp_path / "x"),
                       "--rollouts", str(tmp_path / "empty"), "--config", json.dumps(SMALL)]) == 2
