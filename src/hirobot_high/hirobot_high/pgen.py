"""p_gen: synthetic user interactions for the high-level policy, grounded in the demos and checked
against the task oracle.

For a moment of an episode (the skills done so far, the layout) and a user intent, the generator
writes what the user says (prompt or interjection), what the robot answers, and the atomic command the
robot must issue next, computed by the oracle from the task that the user's words imply. Every
example records its scenario type (paper: negative task, situated correction, specific constraint;
plus implicit request, multi-stage, stop, continue) and response type (confirmation, clarification,
error handling). Phrasings come in families; ``held_out`` families never appear in training.
"""

from __future__ import annotations

import random
from dataclasses import asdict, dataclass, field

from hirobot_sim.scene import Layout
from hirobot_sim.tasks import TaskSpec, make_task

SCENARIOS = ("task_prompt", "negative_task", "specific_constraint", "implicit_request", "multi_stage",
             "situated_correction", "stop", "continue")
RESPONSES = ("confirmation", "clarification", "error_handling", "none")


@dataclass
class Example:
    domain: str
    seed: int
    history: list            # earlier turns: [("user"|"robot"|"command", text)]
    user_text: str           # the prompt or interjection just heard
    utterance: str           # what the robot says now ("" for nothing)
    command: str             # the atomic skill to issue next
    scenario: str
    response: str
    family: str              # phrasing family id, for held-out evaluation
    task: dict = field(default_factory=dict)  # the task the words imply (TaskSpec.to_dict())

    def to_dict(self) -> dict:
        return asdict(self)


# --- phrasing families: {family: [templates]} --------------------------------------------------------
BUSSING_PROMPTS = {
    "bus_all": {"plain": ["bus the table", "clean up the table", "clear the table please"],
                "polite": ["could you clean up this table for me?", "would you mind clearing the table?"],
                "casual": ["tidy all this up", "get rid of everything on the table"]},
    "only_trash": {"plain": ["clean up only the trash", "throw away the trash", "just the trash please"],
                   "polite": ["could you throw out the garbage but leave the dishes?"],
                   "casual": ["bin the rubbish, keep the dishes", "toss the junk only"]},
    "only_dishes": {"plain": ["put away only the dishes", "bus the dishes and utensils"],
                    "polite": ["can you put the dishes in the box and leave the trash?"],
                    "casual": ["just grab the dishes", "dishes only, leave the trash"]},
}
SANDWICH_PROMPTS = {
    "vegetarian": {"plain": ["make me a vegetarian sandwich", "a veggie sandwich please"],
                   "polite": ["could you make me a sandwich? I'm vegetarian"],
                   "casual": ["I don't eat meat, make me a sandwich"]},
    "ham_and_cheese": {"plain": ["make a ham and cheese sandwich"], "polite": ["could I get a ham and cheese sandwich?"],
                       "casual": ["ham and cheese, please"]},
    "meat_lover": {"plain": ["make a sandwich with all the meat"], "polite": ["can you make me a meaty sandwich?"],
                   "casual": ["load it up with meat"]},
    "everything": {"plain": ["make a sandwich with everything"], "polite": ["could you put everything on my sandwich?"],
                   "casual": ["the works, please"]},
}
CONSTRAINTS = {  # words -> ingredient to leave out, and the robot's answer
    "cheese": {"plain": ["make me a sandwich, I'm lactose intolerant"], "polite": ["can you make a sandwich without dairy?"],
               "casual": ["no cheese for me"]},
    "tomato": {"plain": ["make me a sandwich without tomato"], "polite": ["could you leave the tomato off my sandwich?"],
               "casual": ["hold the tomato"]},
    "pickles": {"plain": ["make me a sandwich, I'm allergic to pickles"], "polite": ["no pickles please, I'm allergic"],
                "casual": ["skip the pickles"]},
}
GROCERY_PROMPTS = {
    "sweet:1": {"plain": ["get me something sweet"], "polite": ["could you grab me a sweet snack?"],
                "casual": ["I want something sugary"]},
    "sweet:2": {"plain": ["get me two sweet things"], "polite": ["could you pick two sweets for me?"],
                "casual": ["grab a couple of sweets"]},
    "drinks": {"plain": ["get all the drinks"], "polite": ["could you get me something to drink, all of them?"],
               "casual": ["grab every drink"]},
    "salty_and_sweet": {"plain": ["get me something salty and something sweet"],
                        "polite": ["could you pick one salty and one sweet snack?"], "casual": ["sweet and salty, please"]},
}
NEGATIVE = {"plain": ["don't touch the {thing}", "leave the {thing} alone"], "polite": ["please don't take the {thing}"],
            "casual": ["not the {thing}"]}
STOP = {"plain": ["that's all, no more", "stop, that's enough"], "polite": ["thank you, that's all I need"],
        "casual": ["ok we're done"]}
CONTINUE = {"plain": ["ok, continue", "go on"], "polite": ["thanks, please carry on"], "casual": ["keep going"]}
CONFIRM = {"bussing": "Sure, I'll {goal}.", "sandwich": "Sure, I'll {goal}.", "grocery": "Sure, I'll {goal}."}


def _second_person(goal: str) -> str:
    """The task's goal as the robot says it back: 'get me 2 sweet things' -> 'get you 2 sweet things'."""
    return goal.replace(" me ", " you ")


def _pick(rng: random.Random, families: dict, allowed: set) -> tuple[str, str]:
    names = [f for f in families if f in allowed] or list(families)
    fam = rng.choice(names)
    return fam, rng.choice(families[fam])


class Generator:
    """``examples(layout, plan_labels_done)`` yields oracle-checked examples for one moment."""

    def __init__(self, seed: int = 0, held_out: tuple = ("casual",)):
        self.rng = random.Random(seed)
        self.held_out = set(held_out)

    def families(self, evaluation: bool) -> set:
        return self.held_out if evaluation else {"plain", "polite", "casual"} - self.held_out

    def _next_command(self, layout: Layout, spec: TaskSpec, done: list) -> str:
        from hirobot_sim.expert import plan

        labels = [s[0] for s in plan(layout, spec)]
        for label in labels:
            if label not in done:
                return label
        return "go back to home position"

    def episode_examples(self, layout: Layout, labels: list, evaluation: bool = False) -> list[Example]:
        """Examples at every skill boundary of an episode whose skills were ``labels`` (in order)."""
        out = []
        for k in range(len(labels)):
            out += self.examples(layout, labels[:k], evaluation)
        return out

    def examples(self, layout: Layout, done: list, evaluation: bool = False) -> list[Example]:
        """Examples for the moment after the skills ``done``."""
        allowed = self.families(evaluation)
        out = []
        table = {"table_bussing": BUSSING_PROMPTS, "sandwich": SANDWICH_PROMPTS, "grocery": GROCERY_PROMPTS}[layout.domain]
        for task_name, families in table.items():
            try:
                spec = make_task(layout, task_name)
            except ValueError:
                continue
            fam, text = _pick(self.rng, families, allowed)
            cmd = self._next_command(layout, spec, done)
            scenario = "implicit_request" if layout.domain == "grocery" else "task_prompt"
            domain_key = "bussing" if layout.domain == "table_bussing" else layout.domain
            out.append(Example(layout.domain, layout.seed, [], text, CONFIRM[domain_key].format(goal=_second_person(spec.goal)), cmd,
                               scenario, "confirmation", fam, spec.to_dict()))
        if layout.domain == "sandwich":
            for ingredient, families in CONSTRAINTS.items():
                try:
                    spec = make_task(layout, f"no:{ingredient}")
                except ValueError:
                    continue
                present = any(o.kind == ingredient for o in layout.objects)
                fam, text = _pick(self.rng, families, allowed)
                reply = (f"Sure, I won't put {ingredient} on it." if present
                         else f"There is no {ingredient} here anyway, I'll make it with what we have.")
                out.append(Example(layout.domain, layout.seed, [], text, reply, self._next_command(layout, spec, done),
                                   "specific_constraint", "confirmation" if present else "error_handling", fam,
                                   spec.to_dict()))
        if layout.domain == "table_bussing" and len(layout.objects) > 1:
            spec = make_task(layout, "bus_all")
            victim = self.rng.choice(layout.objects)
            reduced = TaskSpec(spec.domain, f"bus_all_but:{victim.id}", f"bus the table except the {victim.label}",
                               {o: d for o, d in spec.targets.items() if o != victim.id}, [victim.id])
            if reduced.targets:
                fam, tmpl = _pick(self.rng, NEGATIVE, allowed)
                out.append(Example(layout.domain, layout.seed, [("user", self.rng.choice(BUSSING_PROMPTS["bus_all"]["plain"]))],
                                   tmpl.format(thing=victim.label), f"Ok, I'll leave the {victim.label}.",
                                   self._next_command(layout, reduced, done), "negative_task", "confirmation", fam,
                                   reduced.to_dict()))
        fam, text = _pick(self.rng, STOP, allowed)
        out.append(Example(layout.domain, layout.seed, [], text, "Ok, I'll stop here.", "go back to home position",
                           "stop", "confirmation", fam, {}))
        return out
