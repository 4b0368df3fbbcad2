"""p_gen: synthetic conversations for the high-level policy, grounded in the skill-labelled demos and
labelled by the task oracle (intent.py).

For a moment of a demo episode (its layout, the commands carried out so far, a camera frame), the
generator writes a conversation that plausibly led there: the user's prompt, the robot's answers, the
commands it issued, and possibly a fresh interjection. The target is the oracle's next command for the
intent those words express, and what the robot should say back (nothing when the latest words were
already answered). Every example records its scenario type (the paper's negative task, situated
correction, specific constraint, plus implicit request, multi-stage, addition, stop, pause/continue,
unclear input) and response type (confirmation, clarification, error handling, none).

Phrasings come in families (``plain``, ``polite``, ``casual``); the held-out family never reaches
training, so evaluation sees whole phrasing styles the model never saw.
"""

from __future__ import annotations

import random
from dataclasses import asdict, dataclass, field

from hirobot_sim.scene import Layout

from .intent import IntentError, acceptable_commands, held_object, remaining_steps, apply_intent

SCENARIOS = ("task_prompt", "implicit_request", "specific_constraint", "multi_stage", "negative_task",
             "situated_correction", "addition", "stop", "pause", "continue", "unclear")
RESPONSES = ("confirmation", "clarification", "error_handling", "none")
FAMILIES = ("plain", "polite", "casual")


@dataclass
class Example:
    domain: str
    seed: int
    turns: list              # the conversation so far: [[role, text]], role "user" | "robot" | "command"
    command: str             # the atomic skill to issue now
    utterance: str           # what the robot says now ("" for nothing)
    scenario: str
    response: str
    family: str              # phrasing family, for held-out evaluation
    intent: dict             # what the words ask for (intent.py)
    done: list               # commands carried out so far (the episode's skills)
    episode: str = ""        # the demo episode and frame whose images go with it
    frame: int = -1
    acceptable: list = field(default_factory=list)  # every command the oracle accepts here

    def to_dict(self) -> dict:
        return asdict(self)


# --- the lexicon: {intent key: {family: [phrasings]}} -----------------------------------------------
PROMPTS = {
    "table_bussing": {
        "bus_all": {"plain": ["bus the table", "clean up the table", "clear the table"],
                    "polite": ["could you clean up this table for me?", "would you mind clearing the table, please?"],
                    "casual": ["tidy all this up", "get rid of everything on the table"]},
        "only_trash": {"plain": ["clean up only the trash", "throw away the trash", "just the trash"],
                       "polite": ["could you throw out the garbage but leave the dishes?"],
                       "casual": ["bin the rubbish, keep the dishes", "toss the junk only"]},
        "only_dishes": {"plain": ["put away only the dishes", "bus the dishes and utensils"],
                        "polite": ["can you put the dishes in the box and leave the trash?"],
                        "casual": ["just grab the dishes", "dishes only, leave the trash"]},
        "color:yellowish": {"plain": ["bus all the yellowish things", "clean up the yellow things"],
                            "polite": ["could you put away everything that is yellowish?"], "casual": ["yellow stuff only"]},
        "color:white": {"plain": ["bus all the white things", "clean up the white things"],
                        "polite": ["could you clear away the white items?"], "casual": ["white stuff only"]},
        "color:reddish": {"plain": ["bus all the reddish things", "clean up the red things"],
                          "polite": ["could you put away everything reddish?"], "casual": ["red stuff only"]},
        "stages:trash,dishes": {"plain": ["first throw away the trash, then put away the dishes"],
                                "polite": ["could you do the trash first and the dishes after?"],
                                "casual": ["trash first, dishes after"]},
        "stages:dishes,trash": {"plain": ["first put away the dishes, then throw away the trash"],
                                "polite": ["could you do the dishes first and then the trash?"],
                                "casual": ["dishes first, then the junk"]},
    },
    "sandwich": {
        "vegetarian": {"plain": ["make me a vegetarian sandwich", "a veggie sandwich"],
                       "polite": ["could you make me a sandwich? I'm vegetarian"], "casual": ["I don't eat meat, make me a sandwich"]},
        "ham_and_cheese": {"plain": ["make a ham and cheese sandwich"], "polite": ["could I get a ham and cheese sandwich?"],
                           "casual": ["ham and cheese, thanks"]},
        "meat_lover": {"plain": ["make a sandwich with all the meat"], "polite": ["can you make me a meaty sandwich?"],
                       "casual": ["load it up with meat"]},
        "everything": {"plain": ["make a sandwich with everything"], "polite": ["could you put everything on my sandwich?"],
                       "casual": ["the works"]},
        "no:cheese": {"plain": ["make me a sandwich, I'm lactose intolerant", "make a sandwich without cheese"],
                      "polite": ["can you make a sandwich without dairy?"], "casual": ["no cheese for me"]},
        "no:tomato": {"plain": ["make me a sandwich without tomato"], "polite": ["could you leave the tomato off my sandwich?"],
                      "casual": ["hold the tomato"]},
        "no:pickles": {"plain": ["make me a sandwich, I'm allergic to pickles"], "polite": ["no pickles please, I'm allergic"],
                       "casual": ["skip the pickles"]},
    },
    "grocery": {
        "sweet:1": {"plain": ["get me something sweet"], "polite": ["could you grab me a sweet snack?"],
                    "casual": ["I want something sugary"]},
        "sweet:2": {"plain": ["get me two sweet things"], "polite": ["could you pick two sweets for me?"],
                    "casual": ["grab a couple of sweets"]},
        "drinks": {"plain": ["get all the drinks"], "polite": ["could you get me all the drinks?"],
                   "casual": ["grab every drink"]},
        "salty_and_sweet": {"plain": ["get me something salty and something sweet"],
                            "polite": ["could you pick one salty and one sweet snack?"], "casual": ["sweet and salty, please"]},
        "everything": {"plain": ["get one of everything"], "polite": ["could you get me one of each item?"],
                       "casual": ["grab it all"]},
        "items:{item}": {"plain": ["get me the {item}", "I want the {item}"], "polite": ["could you bring me the {item}?"],
                         "casual": ["{item} please"]},
    },
}
CONSTRAINTS = {  # specific constraints as interjections: words -> the selector they rule out
    "dairy": {"plain": ["actually I'm lactose intolerant"], "polite": ["sorry, could you keep it dairy free?"],
              "casual": ["oh wait, no dairy"]},
    "meat": {"plain": ["actually I'm vegetarian"], "polite": ["could you leave out the meat?"], "casual": ["no meat after all"]},
    "pork": {"plain": ["I don't eat pork"], "polite": ["please leave out the pork"], "casual": ["no pork for me"]},
}
NEGATIVE = {"plain": ["don't touch the {thing}", "leave the {thing} alone", "do not take the {thing}"],
            "polite": ["please don't take the {thing}", "could you leave the {thing} where it is?"],
            "casual": ["not the {thing}", "skip the {thing}"]}
ADDITION = {"plain": ["I also want the {thing}", "add the {thing} too", "also the {thing}"],
            "polite": ["could you also get the {thing}?", "could you add the {thing} as well?"],
            "casual": ["oh and the {thing}", "{thing} too"]}
CORRECTION = {"plain": ["that's not trash", "that is a dish, not trash"], "polite": ["sorry, that one isn't trash"],
              "casual": ["nope, that's not garbage"]}
STOP = {"plain": ["that's all, no more", "stop, that's enough", "leave the rest"],
        "polite": ["thank you, that's all I need"], "casual": ["ok we're done", "nah, that's plenty"]}
PAUSE = {"plain": ["wait", "hold on", "stop for a moment"], "polite": ["could you wait a second?"],
         "casual": ["hang on"]}
CONTINUE = {"plain": ["ok, continue", "go on", "you can continue"], "polite": ["thanks, please carry on"],
            "casual": ["keep going", "alright, go ahead"]}
UNCLEAR = {"plain": ["", "asdf qwerty", "um", "bla bla bla"], "polite": ["¿puedes ayudarme?", "kannst du das machen?"],
           "casual": ["zzzz", "hmm mmm"]}

CLARIFY = "Sorry, I didn't understand that. Could you say it again?"
CONFIRM_GOAL = {"bus_all": "clean up the table", "only_trash": "throw away only the trash",
                "only_dishes": "put away only the dishes", "vegetarian": "make you a vegetarian sandwich",
                "ham_and_cheese": "make you a ham and cheese sandwich", "meat_lover": "make you a sandwich with all the meat",
                "everything": "do everything", "drinks": "get all the drinks", "sweet:1": "get you something sweet",
                "sweet:2": "get you two sweet things", "salty_and_sweet": "get you something salty and something sweet",
                "stages:trash,dishes": "do the trash first, then the dishes",
                "stages:dishes,trash": "do the dishes first, then the trash"}


def confirm_prompt(base: str) -> str:
    if base.startswith("color:"):
        return f"Sure, I'll put away the {base[6:]} things."
    if base.startswith("no:"):
        return f"Sure, I won't put {base[3:]} on it."
    if base.startswith("items:"):
        return f"Sure, I'll get the {base[6:]}."
    return f"Sure, I'll {CONFIRM_GOAL.get(base, 'do that')}."


def _thing(layout: Layout, obj_id: str, rng: random.Random) -> str:
    o = layout.object(obj_id)
    same_kind = sum(p.kind == o.kind for p in layout.objects)
    return f"{o.color} {o.kind}" if same_kind > 1 or (layout.domain == "table_bussing" and rng.random() < 0.5) else o.kind


def _op(intent: dict, *op) -> dict:
    return {"base": intent["base"], "ops": intent["ops"] + [list(op)]}


def scenario_of_prompt(domain: str, base: str) -> str:
    if base.startswith("stages:"):
        return "multi_stage"
    if base.startswith("no:") or base == "vegetarian":
        return "specific_constraint"
    if domain == "grocery" and not base.startswith("items:"):
        return "implicit_request"
    return "task_prompt"


class Generator:
    """``moment_examples(layout, done)`` writes oracle-labelled conversations for one moment."""

    def __init__(self, seed: int = 0, held_out: tuple = ("casual",)):
        self.rng = random.Random(seed)
        self.held_out = set(held_out)

    def families(self, evaluation: bool) -> list:
        return sorted(self.held_out) if evaluation else [f for f in FAMILIES if f not in self.held_out]

    def _say(self, table: dict, evaluation: bool, **fmt) -> tuple[str, str]:
        fam = self.rng.choice([f for f in self.families(evaluation) if table.get(f)])
        return fam, self.rng.choice(table[fam]).format(**fmt)

    def prompts(self, layout: Layout, done: list) -> list[str]:
        """Base tasks whose plans contain every command done so far (so the history is consistent)."""
        out = []
        for key in PROMPTS[layout.domain]:
            bases = [key.format(item=o.kind) for o in layout.objects] if "{item}" in key else [key]
            for base in bases:
                try:
                    spec, _ = apply_intent(layout, {"base": base}, [])
                except IntentError:
                    continue
                if len(remaining_steps(layout, spec, done)) == len(remaining_steps(layout, spec, [])) - len(done):
                    out.append(base)
        return sorted(set(out))

    def _example(self, layout, turns, intent, done, scenario, response, family, utterance) -> Example | None:
        try:
            ok = acceptable_commands(layout, intent, done)
        except IntentError:
            return None
        return Example(layout.domain, layout.seed, [list(t) for t in turns], ok[0], utterance, scenario, response,
                       family, intent, list(done), acceptable=ok)

    def moment_examples(self, layout: Layout, done: list, evaluation: bool = False, interjections: int = 3) -> list[Example]:
        """The prompt example and a few interjection examples (fresh and already answered) after ``done``."""
        rng = self.rng
        bases = self.prompts(layout, done)
        if not bases:
            return []
        base = rng.choice(bases)
        fam, text = self._say(PROMPTS[layout.domain][self._key(layout, base)], evaluation, item=base[6:])
        intent = {"base": base, "ops": []}
        scenario = scenario_of_prompt(layout.domain, base)
        history = [("user", text)]
        out = []
        if not done:
            out.append(self._example(layout, history, intent, done, scenario, "confirmation", fam, confirm_prompt(base)))
        history = history + [("robot", confirm_prompt(base))] + [("command", c) for c in done]
        out.append(self._example(layout, history, intent, done, scenario, "none", fam, ""))
        makers = [self._negative, self._addition, self._stop, self._pause, self._continue, self._unclear,
                  self._constraint]
        made = [m(layout, done, intent, history, evaluation) for m in rng.sample(makers, min(interjections, len(makers)))]
        correction = self._correction(layout, done, evaluation)
        if correction is not None:
            made.append(correction)
        for m in made:
            if m is None:
                continue
            before, words, new_intent, scenario, response, utterance, fam = m
            turns = (history if before is None else before) + [("user", words)]
            fresh = self._example(layout, turns, new_intent, done, scenario, response, fam, utterance)
            if fresh is None:
                continue
            out.append(fresh)
            answered = turns + ([("robot", utterance)] if utterance else [])
            out.append(self._example(layout, answered, new_intent, done, scenario, "none", fam, ""))
        return [e for e in out if e is not None]

    def plain_example(self, layout: Layout, task: str, done: list, evaluation: bool = False) -> Example | None:
        """What labelled demos alone give (the no-synthetic-data ablation): the task's own goal as the
        prompt, the commands so far, the next command, no words back."""
        spec, _ = apply_intent(layout, {"base": task}, [])
        return self._example(layout, [("user", spec.goal)] + [("command", c) for c in done], {"base": task, "ops": []},
                             done, scenario_of_prompt(layout.domain, task), "none", "plain", "")

    @staticmethod
    def _key(layout: Layout, base: str) -> str:
        return "items:{item}" if base.startswith("items:") else base

    # -- interjections: each returns (words, ops, scenario, response, utterance, family) or None ----------
    def _remaining_targets(self, layout, intent, done) -> list:
        spec, _ = apply_intent(layout, intent, done)
        picked = set(done)
        from hirobot_sim.expert import pick_label
        return [o for o in spec.targets if o != "basket" and pick_label(layout, o) not in picked
                and layout.object(o).kind != "bread"]

    def _negative(self, layout, done, intent, history, evaluation):
        left = self._remaining_targets(layout, intent, done)
        if not left:
            return None
        obj = self.rng.choice(left)
        thing = _thing(layout, obj, self.rng)
        fam, words = self._say(NEGATIVE, evaluation, thing=thing)
        return None, words, _op(intent, "without", thing), "negative_task", "confirmation", f"Ok, I'll leave the {thing}.", fam

    def _addition(self, layout, done, intent, history, evaluation):
        spec, _ = apply_intent(layout, intent, done)
        if layout.domain == "sandwich" and "put the bread on top" in done:
            return None
        others = [o.id for o in layout.objects if o.id not in spec.targets and o.kind != "bread"]
        from hirobot_sim.catalog import kinds
        absent = [k.name for k in kinds(layout.domain) if k.name not in {o.kind for o in layout.objects} and k.category != "bread"]
        if absent and (not others or self.rng.random() < 0.3):
            thing = self.rng.choice(absent)
            fam, words = self._say(ADDITION, evaluation, thing=thing)
            where = {"table_bussing": "on the table", "sandwich": "left", "grocery": "on the shelf"}[layout.domain]
            return None, words, intent, "addition", "error_handling", f"Sorry, there is no {thing} {where}.", fam
        if not others:
            return None
        obj = self.rng.choice(others)
        thing = _thing(layout, obj, self.rng)
        fam, words = self._say(ADDITION, evaluation, thing=thing)
        return None, words, _op(intent, "add", thing), "addition", "confirmation", f"Ok, I'll get the {thing} too.", fam

    def _stop(self, layout, done, intent, history, evaluation):
        fam, words = self._say(STOP, evaluation)
        reply = {"table_bussing": "Ok, I'll stop here.", "sandwich": "Ok, I'll finish the sandwich now.",
                 "grocery": "Ok, let's go to the checkout."}[layout.domain]
        return None, words, _op(intent, "finish"), "stop", "confirmation", reply, fam

    def _pause(self, layout, done, intent, history, evaluation):
        fam, words = self._say(PAUSE, evaluation)
        return None, words, _op(intent, "pause"), "pause", "confirmation", "Ok, I'm waiting.", fam

    def _continue(self, layout, done, intent, history, evaluation):
        _, wait = self._say(PAUSE, evaluation)
        before = history + [("user", wait), ("robot", "Ok, I'm waiting."), ("command", "go back to home position")]
        fam, words = self._say(CONTINUE, evaluation)
        return before, words, _op(_op(intent, "pause"), "resume"), "continue", "confirmation", "Ok, continuing.", fam

    def _unclear(self, layout, done, intent, history, evaluation):
        fam, words = self._say(UNCLEAR, evaluation)
        return None, words, intent, "unclear", "clarification", CLARIFY, fam

    def _correction(self, layout, done, evaluation):
        """Told "that's not trash" while holding a dish under "only the trash": it goes to the bussing box."""
        held = held_object(layout, done)
        if layout.domain != "table_bussing" or held is None or layout.object(held).kind_info.category == "trash" \
                or "only_trash" not in self.prompts(layout, done[:-1]):
            return None
        pfam, prompt = self._say(PROMPTS["table_bussing"]["only_trash"], evaluation)
        before = [("user", prompt), ("robot", confirm_prompt("only_trash"))] + [("command", c) for c in done]
        fam, words = self._say(CORRECTION, evaluation)
        kind = layout.object(held).kind
        return (before, words, {"base": "only_trash", "ops": [["correct_held"]]}, "situated_correction", "error_handling",
                f"Sorry, the {kind} is not trash. I'll put it in the bussing box.", fam)

    def _constraint(self, layout, done, intent, history, evaluation):
        if layout.domain != "sandwich":
            return None
        left = {layout.object(o).kind for o in self._remaining_targets(layout, intent, done)}
        options = [c for c in CONSTRAINTS if any(c in layout.object(o).kind_info.attributes
                                                  for o in self._remaining_targets(layout, intent, done))]
        if not options or not left:
            return None
        what = self.rng.choice(options)
        fam, words = self._say(CONSTRAINTS[what], evaluation)
        return None, words, _op(intent, "without", what), "specific_constraint", "confirmation", f"Ok, no {what} then.", fam
