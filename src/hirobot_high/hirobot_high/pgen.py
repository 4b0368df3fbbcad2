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

from .intent import IntentError, acceptable_commands, apply_intent, held_object, remaining_steps, select

SCENARIOS = ("task_prompt", "implicit_request", "specific_constraint", "multi_stage", "negative_task",
             "situated_correction", "addition", "stop", "pause", "continue", "unclear")
RESPONSES = ("confirmation", "clarification", "error_handling", "none")
FAMILIES = ("plain", "polite", "casual")
INTERJECTIONS = ("negative", "addition", "stop", "pause", "continue", "unclear", "constraint", "correction")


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
    follows: str = ""        # the scenario of an earlier interjection, answered, under these words
    since: int = 0           # commands done since the latest interjection was answered

    def to_dict(self) -> dict:
        return asdict(self)


# --- the lexicon: {intent key: {family: [phrasings]}} -----------------------------------------------
PROMPTS = {
    "table_bussing": {
        "bus_all": {"plain": ["bus the table", "clean up the table", "clear the table", "put everything away",
                              "clean everything off the table", "bus everything on the table", "clear it all away",
                              "remove everything from the table", "empty the table"],
                    "polite": ["could you clean up this table for me?", "would you mind clearing the table, please?",
                               "please clear everything away", "can you bus this whole table?",
                               "I'd appreciate it if you cleaned the table"],
                    "casual": ["tidy all this up", "get rid of everything on the table"]},
        "only_trash": {"plain": ["clean up only the trash", "throw away the trash", "just the trash",
                                 "throw out the garbage and nothing else", "only throw away the rubbish",
                                 "put the trash in the bin, leave the dishes", "get rid of the waste only",
                                 "bin the garbage but not the dishes", "clear away the disposable stuff"],
                       "polite": ["could you throw out the garbage but leave the dishes?",
                                  "please only take care of the trash", "would you throw away just the rubbish?",
                                  "can you clear the trash and leave the reusable things?"],
                       "casual": ["bin the rubbish, keep the dishes", "toss the junk only"]},
        "only_dishes": {"plain": ["put away only the dishes", "bus the dishes and utensils",
                                  "put the dishes in the bussing box, nothing else", "only the dishware",
                                  "collect the dishes and cutlery", "take the reusable things, leave the trash",
                                  "put away the plates, bowls, cups and utensils only"],
                        "polite": ["can you put the dishes in the box and leave the trash?",
                                   "please collect only the dishes", "would you bus the dishes but not the garbage?"],
                        "casual": ["just grab the dishes", "dishes only, leave the trash"]},
        "color:yellowish": {"plain": ["bus all the yellowish things", "clean up the yellow things",
                                      "put away everything yellow", "only the yellow objects"],
                            "polite": ["could you put away everything that is yellowish?",
                                       "please clear the yellow items"], "casual": ["yellow stuff only"]},
        "color:white": {"plain": ["bus all the white things", "clean up the white things", "put away everything white",
                                  "only the white objects"],
                        "polite": ["could you clear away the white items?", "please take the white things away"],
                        "casual": ["white stuff only"]},
        "color:reddish": {"plain": ["bus all the reddish things", "clean up the red things", "put away everything red",
                                    "clear the red and pink objects"],
                          "polite": ["could you put away everything reddish?", "please clear the red items"],
                          "casual": ["red stuff only"]},
        "stages:trash,dishes": {"plain": ["first throw away the trash, then put away the dishes",
                                          "trash first and then the dishes", "start with the garbage, then the dishes"],
                                "polite": ["could you do the trash first and the dishes after?",
                                           "please throw out the trash before you bus the dishes"],
                                "casual": ["trash first, dishes after"]},
        "stages:dishes,trash": {"plain": ["first put away the dishes, then throw away the trash",
                                          "dishes first and then the trash", "start with the dishes, then the garbage"],
                                "polite": ["could you do the dishes first and then the trash?",
                                           "please bus the dishes before you throw out the trash"],
                                "casual": ["dishes first, then the junk"]},
    },
    "sandwich": {
        "vegetarian": {"plain": ["make me a vegetarian sandwich", "a veggie sandwich", "make a sandwich with no meat",
                                 "a meatless sandwich", "make a sandwich without any meat"],
                       "polite": ["could you make me a sandwich? I'm vegetarian", "please make me a vegetarian sandwich",
                                  "I'd like a sandwich without meat, please"],
                       "casual": ["I don't eat meat, make me a sandwich"]},
        "ham_and_cheese": {"plain": ["make a ham and cheese sandwich", "a ham and cheese sandwich",
                                     "make me a sandwich with ham and cheese"],
                           "polite": ["could I get a ham and cheese sandwich?", "please make a sandwich with ham and cheese"],
                           "casual": ["ham and cheese, thanks"]},
        "meat_lover": {"plain": ["make a sandwich with all the meat", "a sandwich with every meat",
                                 "make me a meat sandwich", "put all the meats on a sandwich"],
                       "polite": ["can you make me a meaty sandwich?", "please make a sandwich with lots of meat"],
                       "casual": ["load it up with meat"]},
        "everything": {"plain": ["make a sandwich with everything", "put every ingredient on the sandwich",
                                 "a sandwich with all the ingredients"],
                       "polite": ["could you put everything on my sandwich?", "please use all the ingredients"],
                       "casual": ["the works"]},
        "no:cheese": {"plain": ["make me a sandwich, I'm lactose intolerant", "make a sandwich without cheese",
                                "a sandwich with no cheese", "make me a dairy-free sandwich"],
                      "polite": ["can you make a sandwich without dairy?", "please leave the cheese off my sandwich"],
                      "casual": ["no cheese for me"]},
        "no:tomato": {"plain": ["make me a sandwich without tomato", "a sandwich with no tomato",
                                "make a sandwich but leave out the tomato"],
                      "polite": ["could you leave the tomato off my sandwich?", "please make it without tomatoes"],
                      "casual": ["hold the tomato"]},
        "no:pickles": {"plain": ["make me a sandwich, I'm allergic to pickles", "a sandwich with no pickles",
                                 "make a sandwich without pickles"],
                       "polite": ["no pickles please, I'm allergic", "could you make it without the pickles?"],
                       "casual": ["skip the pickles"]},
    },
    "grocery": {
        "sweet:1": {"plain": ["get me something sweet", "bring me a sweet snack", "I want a treat",
                              "get me one sugary snack", "I have a sweet tooth"],
                    "polite": ["could you grab me a sweet snack?", "please bring me something with sugar in it"],
                    "casual": ["I want something sugary"]},
        "sweet:2": {"plain": ["get me two sweet things", "bring me two sweet snacks", "two sugary things please",
                              "I want two treats"],
                    "polite": ["could you pick two sweets for me?", "please get me a pair of sweet snacks"],
                    "casual": ["grab a couple of sweets"]},
        "drinks": {"plain": ["get all the drinks", "bring me every drink", "get me all the beverages",
                             "I'm thirsty, get the drinks", "pick up every beverage on the shelf"],
                   "polite": ["could you get me all the drinks?", "please bring me all the beverages"],
                   "casual": ["grab every drink"]},
        "salty_and_sweet": {"plain": ["get me something salty and something sweet", "one salty snack and one sweet one",
                                      "bring me a savory snack and a sweet snack"],
                            "polite": ["could you pick one salty and one sweet snack?",
                                       "please get me a salty thing and a sugary thing"],
                            "casual": ["sweet and salty, please"]},
        "everything": {"plain": ["get one of everything", "bring me one of each item", "get every item on the shelf",
                                 "take one of each thing"],
                       "polite": ["could you get me one of each item?", "please get one of every item"],
                       "casual": ["grab it all"]},
        "items:{item}": {"plain": ["get me the {item}", "I want the {item}", "bring me the {item}", "I'd like some {item}",
                                   "pick up the {item} for me", "I need the {item}"],
                         "polite": ["could you bring me the {item}?", "please get me the {item}",
                                    "would you fetch the {item}, please?"],
                         "casual": ["{item} please"]},
    },
}
CONSTRAINTS = {  # specific constraints as interjections: words -> the selector they rule out
    "dairy": {"plain": ["actually I'm lactose intolerant", "no dairy please", "I can't have dairy"],
              "polite": ["sorry, could you keep it dairy free?", "please don't use anything with milk in it"],
              "casual": ["oh wait, no dairy"]},
    "meat": {"plain": ["actually I'm vegetarian", "no meat please", "I don't eat meat"],
             "polite": ["could you leave out the meat?", "please keep it vegetarian"], "casual": ["no meat after all"]},
    "pork": {"plain": ["I don't eat pork", "no pork please", "nothing made from pork"],
             "polite": ["please leave out the pork", "could you skip anything with pork?"], "casual": ["no pork for me"]},
}
NEGATIVE = {"plain": ["don't touch the {thing}", "leave the {thing} alone", "do not take the {thing}",
                      "keep the {thing} where it is", "leave the {thing}", "don't pick up the {thing}",
                      "not the {thing} please", "I want to keep the {thing}", "forget about the {thing}",
                      "you can leave the {thing} out", "don't put the {thing} away", "let the {thing} be",
                      "keep your hands off the {thing}", "exclude the {thing}", "actually, not the {thing}",
                      "I'd rather you didn't take the {thing}", "drop the {thing} from the list", "no {thing} for now"],
            "polite": ["please don't take the {thing}", "could you leave the {thing} where it is?",
                       "would you skip the {thing}, please?", "please leave the {thing} there",
                       "would you mind leaving the {thing}?", "please skip the {thing} this time",
                       "if you could leave the {thing}, that would be great"],
            "casual": ["not the {thing}", "skip the {thing}"]}
ADDITION = {"plain": ["I also want the {thing}", "add the {thing} too", "also the {thing}", "and the {thing} as well",
                      "take the {thing} too", "get the {thing} as well", "include the {thing}",
                      "the {thing} too please",
                      "grab the {thing} too", "throw in the {thing} as well", "don't forget the {thing}",
                      "and also the {thing}", "I'll have the {thing} too", "put the {thing} on the list",
                      "oh, I want the {thing} too", "add the {thing} to that"],
            "polite": ["could you also get the {thing}?", "could you add the {thing} as well?",
                       "please also take the {thing}", "would you get the {thing} too?",
                       "would you mind getting the {thing} too?", "please include the {thing} as well"],
            "casual": ["oh and the {thing}", "{thing} too"]}
CORRECTION = {"plain": ["that's not trash", "that is a dish, not trash", "that one is not garbage",
                        "no, that goes in the bussing box", "don't throw that away, it's a dish",
                        "that isn't trash", "no, that's not rubbish", "that should not go in the bin",
                        "wrong one, that's a dish", "it's a dish, don't throw it out"],
              "polite": ["sorry, that one isn't trash", "please don't throw that one away, it's reusable",
                         "sorry, that one is a dish", "please put that one in the bussing box instead"],
              "casual": ["nope, that's not garbage"]}
STOP = {"plain": ["that's all, no more", "stop, that's enough", "leave the rest", "that's enough now",
                  "you can stop now", "we're finished", "no more, thanks", "that will be all",
                  "I'm done, stop here", "enough for today",
                  "that's it", "okay, stop", "you're done", "nothing else", "no need to do more",
                  "you can finish now", "that's it for now", "all done", "nothing more, thanks", "stop working now"],
        "polite": ["thank you, that's all I need", "thanks, you can stop there", "that's plenty, thank you",
                   "please stop, I have what I need",
                   "thanks, that's it", "that's enough, thank you", "you can wrap it up now, thanks"],
        "casual": ["ok we're done", "nah, that's plenty"]}
PAUSE = {"plain": ["wait", "hold on", "stop for a moment", "pause", "stop for now",
                   "freeze", "hold it", "just a second", "one second",
                   "wait a bit", "hold still", "stop moving", "give me a second", "just a moment", "hold up",
                   "don't move", "stay put for a second", "hold your position"],
         "polite": ["could you wait a second?", "please pause for a moment", "can you hold on for a bit?",
                    "could you stop for a moment?", "please hold still for a second", "can you wait a moment, please?"],
         "casual": ["hang on"]}
CONTINUE = {"plain": ["ok, continue", "go on", "you can continue", "carry on", "resume", "continue please",
                      "ok, keep working", "you may go on", "go ahead now", "all right, continue",
                      "proceed", "ok, go on", "keep at it", "back to work", "you can resume now",
                      "continue with the task", "okay, you can move again", "all good, continue"],
            "polite": ["thanks, please carry on", "please continue", "you can go on now, thank you",
                       "please go ahead", "you may continue now, thanks", "please resume"],
            "casual": ["keep going", "alright, go ahead"]}
UNCLEAR = {"plain": ["", "asdf qwerty", "um", "bla bla bla"], "polite": ["¿puedes ayudarme?", "kannst du das machen?"],
           "casual": ["zzzz", "hmm mmm"]}

# What the robot says back, one template per answer (``{thing}``: how the user named an object; see
# ``replies``, which writes them all out for the policy's decoding)
CLARIFY = "Sorry, I didn't understand that. Could you say it again?"
LEAVE_REPLY = "Ok, I'll leave the {thing}."
NOT_THERE_REPLY = "Sorry, there is no {thing} {where}."
NOT_THERE_WHERE = {"table_bussing": "on the table", "sandwich": "left", "grocery": "on the shelf"}
ALSO_REPLY = "Ok, I'll get the {thing} too."
STOP_REPLY = {"table_bussing": "Ok, I'll stop here.", "sandwich": "Ok, I'll finish the sandwich now.",
              "grocery": "Ok, let's go to the checkout."}
PAUSE_REPLY = "Ok, I'm waiting."
CONTINUE_REPLY = "Ok, continuing."
NOT_TRASH_REPLY = "Sorry, the {thing} is not trash. I'll put it in the bussing box."
CONSTRAINT_REPLY = "Ok, no {thing} then."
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


def object_names(domain: str) -> list[str]:
    """Every way p_gen's user names one of the domain's objects: its kind, color and kind, an alias."""
    from hirobot_sim.catalog import kinds

    names = set()
    for k in kinds(domain):
        names |= {k.name, *k.aliases, *(f"{c} {k.name}" for c in k.colors)}
    return sorted(names)


def replies(domain: str) -> list[str]:
    """Every sentence the robot says in p_gen's conversations of ``domain`` (and some it never has
    cause to, such as "no {thing} left" for an object there): what the high level may say."""
    names = object_names(domain)
    out = {CLARIFY, STOP_REPLY[domain], PAUSE_REPLY, CONTINUE_REPLY}
    out |= {t.format(thing=n, where=NOT_THERE_WHERE[domain]) for t in (LEAVE_REPLY, NOT_THERE_REPLY, ALSO_REPLY)
            for n in names}
    if domain == "table_bussing":
        out |= {NOT_TRASH_REPLY.format(thing=n) for n in names}
    if domain == "sandwich":
        out |= {CONSTRAINT_REPLY.format(thing=c) for c in CONSTRAINTS}
    for base in PROMPTS[domain]:
        out |= {confirm_prompt(base.format(item=n)) for n in names} if "{item}" in base else {confirm_prompt(base)}
    return sorted(out)


# Once answered, most interjections leave a task that goes on: the same words some commands back, with
# those commands done since, are what the node's history holds a while later (with every interjection
# last in the history, the VLM read the command after an answered one as still under way and repeated it)
GOES_ON = ("negative_task", "addition", "continue", "unclear", "specific_constraint")
# How often an answered interjection gets a second one on top: the words compose ("don't touch the bowl",
# then "that's all") and each is read as what it says (trained on single interjections, the VLM took
# "leave the rest" after "that's not trash" for "continue")
FOLLOW_UP_SHARE = 0.3
NEGATIVE_NEXT_SHARE = 0.5  # how often a training "don't touch X" names the object the plan would take next
FAILED_ATTEMPT_SHARE = 0.25  # how often a training conversation's history holds a missed pick (failed_attempt)
ALIAS_SHARE = 0.3  # how often training words name an object by one of the catalog's other words for it


def failed_attempt(layout: Layout, ex: Example, rng: random.Random) -> list | None:
    """``ex``'s turns with a failed attempt in the command history: a pick of an object still there (its
    pick not in ``ex.done``, so the frame shows it), alone or with the put that followed a missed grasp,
    where the gripper was empty. The label stays the oracle's for the state. In the closed loop the
    history holds every command issued, made or missed; written from demos alone, every pick in it had
    worked, and after a missed one the VLM asked for what the user had excluded since (README).
    None where no such attempt fits."""
    from hirobot_sim.expert import pick_label, place_label

    try:
        spec, _ = apply_intent(layout, {"base": ex.intent["base"]}, [])
    except IntentError:
        return None
    still = [o for o in spec.targets if o != "basket" and layout.object(o).kind != "bread"
             and pick_label(layout, o) not in ex.done]
    # before a pick the gripper is empty; so it is at the end when nothing is held and no words are due
    spots = [i for i, (role, text) in enumerate(ex.turns[:len(ex.turns) - ex.since]) if role == "command"
             and text.startswith("pick up")]
    if ex.turns[-1][0] == "command" and not ex.since and held_object(layout, ex.done) is None:
        spots.append(len(ex.turns))
    if not still or not spots:
        return None
    obj, at = rng.choice(still), rng.choice(spots)
    attempt = [["command", pick_label(layout, obj)]]
    if rng.random() < 0.5:
        attempt.append(["command", place_label(layout, obj, spec.targets[obj], first_bread=False)])
    return ex.turns[:at] + attempt + ex.turns[at:]


def _alias(layout: Layout, obj_id: str, rng: random.Random, evaluation: bool) -> str | None:
    """In training, now and then one of the catalog's other words for an object ("crisps") that names
    it alone. The held-out words never use one, so the synthetic test set stays the one earlier models
    were measured on."""
    aliases = layout.object(obj_id).kind_info.aliases
    if evaluation or not aliases or rng.random() >= ALIAS_SHARE:
        return None
    alias = rng.choice(aliases)
    return alias if select(layout, alias) == [obj_id] else None


def _thing(layout: Layout, obj_id: str, rng: random.Random, evaluation: bool = False) -> str:
    """How the user names an object: its kind, with its color where the kind is not unique (or at
    random on the table), or an alias (_alias)."""
    alias = _alias(layout, obj_id, rng, evaluation)
    if alias:
        return alias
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

    def say(self, table: dict, evaluation: bool, **fmt) -> tuple[str, str]:
        """(family, words) from a phrasing table, in one of the families ``evaluation`` allows."""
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

    def prompt_words(self, layout: Layout, base: str, evaluation: bool = False, item: str | None = None) -> tuple[str, str]:
        """(family, words) of a prompt that asks for the base task ``base``; ``item`` names an
        ``items:`` task's item (default: the catalog's name in ``base``)."""
        return self.say(PROMPTS[layout.domain][self._key(layout, base)], evaluation, item=base[6:] if item is None else item)

    def interjection(self, kind: str, layout: Layout, done: list, intent: dict, history: list, evaluation: bool = False):
        """User words of ``kind`` (``INTERJECTIONS``) for this moment, drawn as the training conversations
        draw them: (turns before them or None, words, intent after them, scenario, response, reply,
        family), or None where words of that kind do not fit it (nothing left to exclude, no dish held)."""
        if kind not in INTERJECTIONS:
            raise ValueError(f"no interjection kind {kind!r}; the kinds are {', '.join(INTERJECTIONS)}")
        if kind == "correction":
            return self._correction(layout, done, evaluation)
        return {"negative": self._negative, "addition": self._addition, "stop": self._stop, "pause": self._pause,
                "continue": self._continue, "unclear": self._unclear,
                "constraint": self._constraint}[kind](layout, done, intent, history, evaluation)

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
        item = base[6:]
        if base.startswith("items:"):
            item = _alias(layout, select(layout, item)[0], rng, evaluation) or item
        fam, text = self.prompt_words(layout, base, evaluation, item)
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
            pair = self._interjection(layout, done, history, m)
            out += pair
            if pair and rng.random() < FOLLOW_UP_SHARE:
                first = rng.choice(pair[1:])  # answered just now, or some commands back
                later = rng.choice(makers)
                out += self._interjection(layout, done, first.turns, later(layout, done, first.intent, first.turns, evaluation),
                                          follows=first.scenario)
        return [e for e in out if e is not None]

    def _interjection(self, layout, done, history, made, follows: str = "") -> list[Example]:
        """Fresh words (answered now), the same words answered and, where the task goes on after them,
        the words answered some commands back with those commands done since. ``history`` ends with
        the commands in ``done``."""
        if made is None:
            return []
        before, words, intent, scenario, response, utterance, fam = made
        turns = (history if before is None else before) + [("user", words)]
        fresh = self._example(layout, turns, intent, done, scenario, response, fam, utterance)
        if fresh is None:
            return []
        reply = [("robot", utterance)] if utterance else []
        out = [fresh, self._example(layout, turns + reply, intent, done, scenario, "none", fam, "")]
        if done and scenario in GOES_ON and not follows:
            k = self.rng.randrange(len(done))
            at = len(history) - len(done) + k
            aside = [] if before is None else before[len(history):]  # the pause a "continue" answers
            earlier = history[:at] + aside + [("user", words)] + reply + [("command", c) for c in done[k:]]
            out.append(self._example(layout, earlier, intent, done, scenario, "none", fam, ""))
            out[-1].since = len(done) - k
        for ex in out:
            ex.follows = follows
        return out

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
        # Training leans on the hard case, the object the plan takes next (its label moves on to another);
        # evaluation draws as before, so the held-out synthetic set is unchanged.
        if not evaluation and self.rng.random() < NEGATIVE_NEXT_SHARE:
            obj = left[0]
        else:
            obj = self.rng.choice(left)
        thing = _thing(layout, obj, self.rng, evaluation)
        fam, words = self.say(NEGATIVE, evaluation, thing=thing)
        return None, words, _op(intent, "without", thing), "negative_task", "confirmation", LEAVE_REPLY.format(thing=thing), fam

    def _addition(self, layout, done, intent, history, evaluation):
        spec, _ = apply_intent(layout, intent, done)
        if layout.domain == "sandwich" and "put the bread on top" in done:
            return None
        others = [o.id for o in layout.objects if o.id not in spec.targets and o.kind != "bread"]
        from hirobot_sim.catalog import kinds
        absent = [k.name for k in kinds(layout.domain) if k.name not in {o.kind for o in layout.objects} and k.category != "bread"]
        if absent and (not others or self.rng.random() < 0.3):
            thing = self.rng.choice(absent)
            fam, words = self.say(ADDITION, evaluation, thing=thing)
            reply = NOT_THERE_REPLY.format(thing=thing, where=NOT_THERE_WHERE[layout.domain])
            return None, words, intent, "addition", "error_handling", reply, fam
        if not others:
            return None
        obj = self.rng.choice(others)
        thing = _thing(layout, obj, self.rng, evaluation)
        fam, words = self.say(ADDITION, evaluation, thing=thing)
        return None, words, _op(intent, "add", thing), "addition", "confirmation", ALSO_REPLY.format(thing=thing), fam

    def _stop(self, layout, done, intent, history, evaluation):
        fam, words = self.say(STOP, evaluation)
        return None, words, _op(intent, "finish"), "stop", "confirmation", STOP_REPLY[layout.domain], fam

    def _pause(self, layout, done, intent, history, evaluation):
        fam, words = self.say(PAUSE, evaluation)
        return None, words, _op(intent, "pause"), "pause", "confirmation", PAUSE_REPLY, fam

    def _continue(self, layout, done, intent, history, evaluation):
        _, wait = self.say(PAUSE, evaluation)
        before = history + [("user", wait), ("robot", PAUSE_REPLY), ("command", "go back to home position")]
        fam, words = self.say(CONTINUE, evaluation)
        return before, words, _op(_op(intent, "pause"), "resume"), "continue", "confirmation", CONTINUE_REPLY, fam

    def _unclear(self, layout, done, intent, history, evaluation):
        fam, words = self.say(UNCLEAR, evaluation)
        return None, words, intent, "unclear", "clarification", CLARIFY, fam

    def _correction(self, layout, done, evaluation):
        """Told "that's not trash" while holding a dish under "only the trash": it goes to the bussing box."""
        held = held_object(layout, done)
        if layout.domain != "table_bussing" or held is None or layout.object(held).kind_info.category == "trash" \
                or "only_trash" not in self.prompts(layout, done[:-1]):
            return None
        pfam, prompt = self.say(PROMPTS["table_bussing"]["only_trash"], evaluation)
        before = [("user", prompt), ("robot", confirm_prompt("only_trash"))] + [("command", c) for c in done]
        fam, words = self.say(CORRECTION, evaluation)
        kind = layout.object(held).kind
        return (before, words, {"base": "only_trash", "ops": [["correct_held"]]}, "situated_correction", "error_handling",
                NOT_TRASH_REPLY.format(thing=kind), fam)

    def _constraint(self, layout, done, intent, history, evaluation):
        if layout.domain != "sandwich":
            return None
        left = {layout.object(o).kind for o in self._remaining_targets(layout, intent, done)}
        options = [c for c in CONSTRAINTS if any(c in layout.object(o).kind_info.attributes
                                                  for o in self._remaining_targets(layout, intent, done))]
        if not options or not left:
            return None
        what = self.rng.choice(options)
        fam, words = self.say(CONSTRAINTS[what], evaluation)
        return None, words, _op(intent, "without", what), "specific_constraint", "confirmation", CONSTRAINT_REPLY.format(thing=what), fam
