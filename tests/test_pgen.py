"""p_gen and the task oracle: labels are the oracle's, every scenario type is produced, held-out
phrasing families never reach training, and the hand-written test set is valid and unlike the templates."""

from __future__ import annotations

import collections
import json
import pathlib

import pytest

from hirobot_high import pgen
from hirobot_high.data import domain_skills
from hirobot_high.intent import acceptable_commands, apply_intent, next_command, remaining_steps, select
from hirobot_high.pgen import RESPONSES, SCENARIOS, Generator
from hirobot_sim.scene import DOMAINS, sample_layout

HANDWRITTEN = pathlib.Path(__file__).parent / "data" / "handwritten_interactions.jsonl"


def walk(gen: Generator, domain: str, seeds=range(6), evaluation=False):
    """Examples at every step of each seed's plan for a task the layout supports."""
    for seed in seeds:
        layout = sample_layout(domain, seed)
        spec, _ = apply_intent(layout, {"base": gen.prompts(layout, [])[0]}, [])
        steps = remaining_steps(layout, spec, [])
        for k in range(len(steps)):
            yield layout, steps[:k], gen.moment_examples(layout, steps[:k], evaluation)


@pytest.mark.parametrize("domain", DOMAINS)
def test_labels_are_the_oracles_and_commands_are_skills(domain):
    skills = set(domain_skills(domain))
    checked = 0
    for layout, done, examples in walk(Generator(seed=1), domain):
        for ex in examples:
            assert ex.command == next_command(layout, ex.intent, done), ex
            assert ex.command in ex.acceptable and set(ex.acceptable) <= skills, ex
            assert (ex.utterance != "") == (ex.turns[-1][0] == "user"), ex  # answer fresh words, only those
            checked += 1
    assert checked > 100


def test_oracle_follows_the_words():
    layout = sample_layout("table_bussing", 1004)  # white take-out container, black spoon, white bowl, blue cup
    everything = acceptable_commands(layout, {"base": "bus_all"}, [])
    assert "pick up the white bowl" in everything
    no_bowl = acceptable_commands(layout, {"base": "bus_all", "ops": [["without", "bowl"]]}, [])
    assert "pick up the white bowl" not in no_bowl and no_bowl
    assert acceptable_commands(layout, {"base": "only_trash"}, []) == ["pick up the white take-out container"]
    assert acceptable_commands(layout, {"base": "bus_all", "ops": [["pause"]]}, []) == ["go back to home position"]
    resumed = acceptable_commands(layout, {"base": "bus_all", "ops": [["pause"], ["resume"]]}, [])
    assert resumed == everything
    # holding the bowl under "only the trash", told it is not trash: it goes to the bussing box
    held = acceptable_commands(layout, {"base": "only_trash", "ops": [["correct_held"]]}, ["pick up the white bowl"])
    assert held == ["put the bowl in the bussing box"]
    # "that's all" after one object: nothing more is picked
    done = ["pick up the white take-out container", "put the take-out container in the trash bin"]
    assert acceptable_commands(layout, {"base": "bus_all", "ops": [["finish"]]}, done) == ["go back to home position"]


def test_every_scenario_and_response_type_is_generated():
    seen = collections.Counter()
    gen = Generator(seed=2)
    for domain in DOMAINS:
        for _, _, examples in walk(gen, domain, seeds=range(12)):
            seen.update((ex.scenario, ex.response) for ex in examples)
    assert {s for s, _ in seen} == set(SCENARIOS)
    assert {r for _, r in seen} == set(RESPONSES)


@pytest.mark.parametrize("domain", DOMAINS)
def test_every_reply_and_robot_turn_is_one_the_policy_may_say(domain):
    """``replies`` is the high level's whole repertoire (its utterances are decoded inside it), so it must
    hold every sentence the conversations have the robot say, in training and held-out words alike."""
    allowed = set(pgen.replies(domain))
    said = collections.Counter()
    for evaluation in (False, True):
        for _, _, examples in walk(Generator(seed=5), domain, seeds=range(10), evaluation=evaluation):
            for ex in examples:
                for text in [ex.utterance] + [t for who, t in ex.turns if who == "robot"]:
                    if text:
                        assert text in allowed, text
                        said[text] += 1
    assert len(said) >= 10, said  # the walk did reach the answers, not only the silent moments


def test_answered_words_stay_in_the_history_while_the_task_goes_on():
    """The same words some commands back: those commands are the last ones done, none of them goes
    against the words, and the label is still the oracle's for everything done."""
    seen = collections.Counter()
    for domain in DOMAINS:
        for layout, done, examples in walk(Generator(seed=5), domain):
            for ex in examples:
                if not ex.since:
                    continue
                seen[ex.scenario] += 1
                assert ex.scenario in pgen.GOES_ON and ex.response == "none" and not ex.utterance, ex
                assert 0 < ex.since <= len(done), ex
                assert ex.turns[-ex.since:] == [["command", c] for c in done[-ex.since:]], ex
                last_user = max(i for i, t in enumerate(ex.turns) if t[0] == "user")
                assert all(t[0] == "command" for t in ex.turns[last_user + 1:] if t[0] != "robot"), ex
                # the commands done since fit the words: an object left out was never picked
                for op in ex.intent["ops"]:
                    if op[0] == "without" and layout.domain == "table_bussing":
                        assert not any(op[1] in c for c in done), ex
    assert set(seen) >= {"negative_task", "addition", "continue", "unclear"}, seen


def test_a_second_interjection_is_read_on_top_of_the_first():
    follow = collections.Counter()
    gen = Generator(seed=4)
    for domain in DOMAINS:
        for layout, done, examples in walk(gen, domain):
            for ex in examples:
                if not ex.follows:
                    continue
                follow[(ex.follows, ex.scenario)] += 1
                users = [t for t in ex.turns if t[0] == "user"]
                assert len(users) >= 3 or ex.follows == "situated_correction" and len(users) >= 2, ex
                # the first interjection's ops come first, then the new words' own
                if ex.scenario in ("negative_task", "stop", "pause") and ex.follows in ("negative_task", "stop", "pause",
                                                                                      "situated_correction"):
                    assert len(ex.intent["ops"]) >= 2, ex
    assert len(follow) > 15
    # the demo's case: "that's not trash", answered, then a stop (a rare draw: more bussing seeds until one)
    more = (ex for layout, done, exs in walk(gen, "table_bussing", seeds=range(6, 40)) for ex in exs)
    assert follow[("situated_correction", "stop")] > 0 or any(
        (ex.follows, ex.scenario) == ("situated_correction", "stop") for ex in more)
    layout = sample_layout("table_bussing", 1004)
    held = ["pick up the white take-out container", "put the take-out container in the trash bin", "pick up the white bowl"]
    both = {"base": "only_trash", "ops": [["correct_held"], ["finish"]]}
    assert acceptable_commands(layout, both, held) == ["put the bowl in the bussing box"]
    assert acceptable_commands(layout, both, held + ["put the bowl in the bussing box"]) == ["go back to home position"]


def test_training_negatives_lean_on_the_object_the_plan_takes_next():
    """"Don't touch X" is hard when X is what the robot would pick next: training names that object in
    over half its negatives, where a uniform draw (evaluation's, unchanged) names it in 1 / len(left)."""
    from hirobot_sim.expert import pick_label

    def hard_share(evaluation):
        hard = total = 0
        for layout, done, examples in walk(Generator(seed=5), "table_bussing", seeds=range(40), evaluation=evaluation):
            for ex in examples:
                if ex.scenario != "negative_task" or ex.response != "confirmation" or ex.follows:
                    continue
                prior = dict(ex.intent, ops=ex.intent["ops"][:-1])
                picks = [s for s in remaining_steps(layout, apply_intent(layout, prior, done)[0], done)
                         if s.startswith("pick up")]
                if len(picks) < 2:  # only one left: any choice is the next one
                    continue
                total += 1
                hard += picks[0] in {pick_label(layout, o) for o in select(layout, ex.intent["ops"][-1][1])}
        assert total > 20
        return hard / total

    train, held = hard_share(False), hard_share(True)
    assert train > 0.55 and train > held + 0.15, (train, held)  # measured 0.67 vs 0.42


def test_told_to_leave_the_only_object_left_the_arm_goes_home():
    """The closed loop's other miss (README): the excluded object is all that is left, and the model picked
    it anyway. Training holds that moment, fresh and answered, labelled home."""
    from hirobot_high.intent import HOME
    from hirobot_sim.expert import pick_label

    found = collections.Counter()
    for layout, done, examples in walk(Generator(seed=2), "table_bussing", seeds=range(30)):
        for ex in examples:
            if ex.scenario != "negative_task" or ex.follows or ex.intent["ops"][-1][0] != "without":
                continue
            prior = dict(ex.intent, ops=ex.intent["ops"][:-1])
            left = remaining_steps(layout, apply_intent(layout, prior, done)[0], done)
            excluded = {pick_label(layout, o) for o in select(layout, ex.intent["ops"][-1][1])}
            if left[0] in excluded and left[2:] == [HOME]:  # its pick, its put, home: nothing else
                assert ex.command == HOME and ex.acceptable == [HOME], ex
                found[ex.response] += 1
    assert found["confirmation"] >= 3 and found["none"] >= 3, found


def test_interjections_drawn_for_a_moment_are_the_oracles():
    """``Generator.interjection`` (what the DAgger rollouts ask for at run time) gives each kind's words
    where they fit, with the intent the oracle reads from them, and None where they do not."""
    from hirobot_high.intent import HOME

    layout = sample_layout("table_bussing", 1004)  # white take-out container, black spoon, white bowl, blue cup
    gen = Generator(seed=4)
    _, prompt = gen.prompt_words(layout, "only_trash")
    assert prompt in pgen.PROMPTS["table_bussing"]["only_trash"]["plain"] + pgen.PROMPTS["table_bussing"]["only_trash"]["polite"]
    intent, history = {"base": "bus_all", "ops": []}, [("user", "clean the table")]
    for kind in pgen.INTERJECTIONS:
        made = gen.interjection(kind, layout, [], intent, history)
        if kind in ("correction", "constraint"):  # nothing held yet; constraints are sandwich's
            assert made is None, kind
            continue
        _, words, after, scenario, response, reply, family = made
        assert family != "casual" and (words or kind == "unclear"), made
        ok = acceptable_commands(layout, after, [])
        if kind == "negative":
            excluded = after["ops"][-1][1]
            assert after["ops"][-1][0] == "without" and reply == f"Ok, I'll leave the {excluded}."
            assert not any(excluded in c for c in ok), (excluded, ok)
        if kind in ("stop", "pause"):
            assert ok == [HOME], (kind, ok)
    held = ["pick up the white bowl"]
    correction = gen.interjection("correction", layout, held, {"base": "only_trash", "ops": []}, history)
    assert correction[3] == "situated_correction" and acceptable_commands(layout, correction[2], held) == \
        ["put the bowl in the bussing box"]
    with pytest.raises(ValueError, match="no interjection kind 'shout'"):
        gen.interjection("shout", layout, [], intent, history)


def test_held_out_families_never_reach_training():
    gen = Generator(seed=3, held_out=("casual",))
    train = [ex for d in DOMAINS for _, _, exs in walk(gen, d) for ex in exs]
    held = [ex for d in DOMAINS for _, _, exs in walk(gen, d, evaluation=True) for ex in exs]
    assert train and held
    assert all(ex.family != "casual" for ex in train) and all(ex.family == "casual" for ex in held)
    train_words = {t[1] for ex in train for t in ex.turns if t[0] == "user"}
    held_words = {ex.turns[-1][1] for ex in held if ex.turns[-1][0] == "user" and ex.response != "none"}
    assert held_words and not (held_words - {""}) & train_words


def test_handwritten_set_is_valid_and_unlike_the_templates():
    rows = [json.loads(line) for line in HANDWRITTEN.read_text().splitlines()]
    assert len(rows) >= 100
    templates = set()
    for table in [*pgen.PROMPTS.values(), pgen.CONSTRAINTS, pgen.NEGATIVE, pgen.ADDITION, pgen.CORRECTION,
                  pgen.STOP, pgen.PAUSE, pgen.CONTINUE, pgen.UNCLEAR]:
        for fams in (table.values() if "plain" not in table else [table]):
            for phrasings in fams.values():
                templates.update(p.split("{")[0].strip().lower() for p in phrasings)
    for row in rows:
        layout = sample_layout(row["domain"], row["seed"])
        assert acceptable_commands(layout, row["intent"], []), row  # the intent applies to that layout
        for words in row["said"]:
            assert words.lower() not in templates, words
    assert {r["scenario"] for r in rows} >= {"task_prompt", "negative_task", "specific_constraint", "implicit_request",
                                            "situated_correction", "addition", "stop", "pause", "continue", "unclear"}


def test_oversampling_repeats_one_scenario_and_refuses_a_bad_spec():
    from hirobot_high.data import oversample

    examples = [ex for _, _, exs in walk(Generator(seed=6), "table_bussing", seeds=range(2)) for ex in exs]
    count = collections.Counter(ex.scenario for ex in examples)
    more = collections.Counter(ex.scenario for ex in oversample(examples, "negative_task=3"))
    assert count["negative_task"] and more["negative_task"] == 3 * count["negative_task"]
    assert all(more[s] == n for s, n in count.items() if s != "negative_task")
    assert oversample(examples, "") == examples
    for bad in ("negative=2", "negative_task", "negative_task=0", "negative_task=x"):
        with pytest.raises(ValueError, match="SCENARIO=K"):
            oversample(examples, bad)


def test_moves_to_the_start_pose_before_picks_are_not_decisions(tmp_path):
    """A demo recorded with --ready-before-picks has a "go back to home position" segment before every
    pick but the first; the high level's data reads the plan's own steps from it, the final home once."""
    from hirobot_high.data import planned_segments
    from hirobot_sim.episodes import DemoDataset, record_episode
    from hirobot_sim.expert import plan

    assert record_episode("sandwich", 3, tmp_path, primitive_prob=0.0, ready_before_picks=True)["success"]
    ep = DemoDataset(tmp_path).episode(0)
    labels = [seg["label"] for seg in ep.segments]
    assert labels.count("go back to home position") > 2
    read = [(seg["label"], done) for _, seg, done, _ in planned_segments(ep)]
    steps = [step[0] for step in plan(sample_layout("sandwich", 3), ep.task)]
    assert [label for label, _ in read] == steps
    assert all(done == steps[:i] for i, (_, done) in enumerate(read))
