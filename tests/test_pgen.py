"""p_gen: synthetic interactions are consistent with the task oracle, cover the scenario types, and
keep held-out phrasing families out of training."""

from __future__ import annotations

import pytest

from hirobot_high.pgen import SCENARIOS, Generator
from hirobot_sim.expert import plan
from hirobot_sim.scene import DOMAINS, sample_layout
from hirobot_sim.tasks import TaskSpec


@pytest.mark.parametrize("domain", DOMAINS)
def test_every_label_is_the_oracles_next_command(domain):
    gen = Generator(seed=1)
    checked = 0
    for seed in range(5):
        layout = sample_layout(domain, seed)
        labels = [s[0] for s in plan(layout, TaskSpec.from_dict(gen.examples(layout, [])[0].task))]
        for done_k in range(len(labels)):
            for ex in gen.examples(layout, labels[:done_k]):
                if not ex.task:
                    assert ex.command == "go back to home position"
                    continue
                oracle = [s[0] for s in plan(layout, TaskSpec.from_dict(ex.task))]
                expected = next((lab for lab in oracle if lab not in labels[:done_k]), "go back to home position")
                assert ex.command == expected, ex
                checked += 1
    assert checked > 20


def test_scenarios_and_responses_are_covered_and_recorded():
    gen = Generator(seed=2)
    seen = set()
    for domain in DOMAINS:
        for seed in range(10):
            for ex in gen.examples(sample_layout(domain, seed), []):
                assert ex.scenario in SCENARIOS and ex.user_text and ex.command
                seen.add((ex.scenario, ex.response))
    scenarios = {s for s, _ in seen}
    assert {"task_prompt", "negative_task", "specific_constraint", "implicit_request", "stop"} <= scenarios
    assert {"confirmation", "error_handling"} <= {r for _, r in seen}


def test_held_out_families_never_reach_training():
    gen = Generator(seed=3, held_out=("casual",))
    train = [ex for d in DOMAINS for s in range(8) for ex in gen.examples(sample_layout(d, s), [])]
    held = [ex for d in DOMAINS for s in range(8) for ex in gen.examples(sample_layout(d, s), [], evaluation=True)]
    assert train and held
    assert all(ex.family != "casual" for ex in train) and all(ex.family == "casual" for ex in held)
    assert not {ex.user_text for ex in train} & {ex.user_text for ex in held}
