"""The task oracle of the high level: what the user's words mean for the task, and which commands are
consistent with them in the current state.

An *intent* is what a conversation so far asks for, as data: a base task from the task library plus
the edits later interjections made, e.g.
  {"base": "only_trash", "ops": [["without", "napkin"], ["add", "blue bowl"]]}
  {"base": "items:soda", "ops": [["add", "KitKat"], ["finish"]]}
Ops: ``without``/``add`` a selector (an object's "color kind", its kind, its category such as
"trash" or "dishes", or an attribute such as "meat" or "chocolate"); ``finish`` (that's all: drop what
is left, but still close the sandwich / bring the basket); ``pause`` / ``resume``; ``correct_held``
(the object in the gripper was wrong: put it where it belongs). The same code judges the generator's
labels, the hand-written test set and every prediction in evaluation (instruction accuracy).
"""

from __future__ import annotations

import collections

from hirobot_sim.catalog import COLOR_FAMILIES
from hirobot_sim.expert import BASKET_PICK, BASKET_PUT, pick_label, place_label, plan
from hirobot_sim.scene import Layout
from hirobot_sim.tasks import TaskSpec, grocery_choices, make_task

HOME = "go back to home position"
CATEGORY_WORDS = {"trash": {"trash"}, "dishes": {"dish", "utensil"}, "utensils": {"utensil"}, "dish": {"dish"}}


class IntentError(ValueError):
    """An intent that does not apply to this layout (unknown task or selector)."""


def select(layout: Layout, selector: str) -> list[str]:
    """Object ids a selector names: "blue bowl", "bowl", "trash", "dishes", "meat", "yellowish"."""
    s = selector.strip().lower()
    out = []
    for o in layout.objects:
        names = {o.kind.lower(), *(a.lower() for a in o.kind_info.aliases)}
        if (s in names or s == f"{o.color} {o.kind}".lower() or s in {n + "s" for n in names}
                or o.kind_info.category in CATEGORY_WORDS.get(s, {s})
                or s in o.kind_info.attributes or (s in COLOR_FAMILIES and o.color in COLOR_FAMILIES[s])):
            out.append(o.id)
    return out


def natural_destination(layout: Layout, obj_id: str) -> str:
    if layout.domain == "table_bussing":
        return "trash_bin" if layout.object(obj_id).kind_info.category == "trash" else "bussing_box"
    return {"sandwich": "cutting_board", "grocery": "basket"}[layout.domain]


def base_spec(layout: Layout, base: str) -> TaskSpec:
    """A library task, or "items:kind,kind" (grocery: exactly these), or "stages:sel,sel" (in this order)."""
    if base.startswith("items:") or base.startswith("stages:"):
        ordered = []
        for sel in base.split(":", 1)[1].split(","):
            ids = select(layout, sel)
            if not ids:
                raise IntentError(f"nothing here is {sel!r}")
            ordered += [i for i in (ids[:1] if base.startswith("items:") else
                                    sorted(ids, key=lambda i: -layout.object(i).pos[0])) if i not in ordered]
        targets = {i: natural_destination(layout, i) for i in ordered}
        if layout.domain == "grocery":
            targets["basket"] = "table"
        forbidden = [o.id for o in layout.objects if o.id not in targets]
        return TaskSpec(layout.domain, base, base, targets, forbidden)
    try:
        return make_task(layout, base)
    except ValueError as e:
        raise IntentError(str(e)) from None


def choice_specs(layout: Layout, base: str) -> list[TaskSpec]:
    """Every task a base's words allow, the library's own first. "Two sweet things" is met by any two
    of the sweets, "something salty and something sweet" by any such pair; the library picks the first
    on the shelf, and an oracle that knew only that one judged "pick up the Twix" wrong for "two sweet
    things"."""
    spec = base_spec(layout, base)
    out = [spec]
    for chosen in grocery_choices(layout, base) if layout.domain == "grocery" else []:
        alt = _with_targets(spec, layout, {**{o: "basket" for o in chosen}, "basket": "table"})
        if all(alt.targets != s.targets for s in out):
            out.append(alt)
    return out


def _with_targets(spec: TaskSpec, layout: Layout, targets: dict) -> TaskSpec:
    return TaskSpec(spec.domain, spec.name, spec.goal, targets, [o.id for o in layout.objects if o.id not in targets])


def add_targets(spec: TaskSpec, layout: Layout, ids: list) -> TaskSpec:
    """New objects join before the closing steps: the top bread, the basket's trip to the table."""
    items = [(o, d) for o, d in spec.targets.items()]
    tail = []
    if layout.domain == "sandwich" and items and layout.object(items[-1][0]).kind == "bread":
        tail = [items.pop()]
    if layout.domain == "grocery":
        tail = [(o, d) for o, d in items if o == "basket"]
        items = [(o, d) for o, d in items if o != "basket"]
    have = {o for o, _ in items + tail}
    items += [(i, natural_destination(layout, i)) for i in ids if i not in have]
    if layout.domain == "grocery" and not tail:
        tail = [("basket", "table")]
    return _with_targets(spec, layout, dict(items + tail))


def held_object(layout: Layout, done: list[str]) -> str | None:
    """The object in the gripper after the commands ``done`` (the last pick without its place)."""
    if not done or not done[-1].startswith("pick up"):
        return None
    label = done[-1]
    if label == BASKET_PICK:
        return "basket"
    cands = [o.id for o in layout.objects if pick_label(layout, o.id) == label]
    return cands[0] if cands else None


def done_objects(layout: Layout, done: list[str]) -> set:
    """Objects picked and already let go of (put where their place command said)."""
    held = held_object(layout, done)
    picked = set(done)
    return {o.id for o in layout.objects if pick_label(layout, o.id) in picked and o.id != held}


# the picks a finish ("that's all") still leaves to do: the sandwich's top slice, the basket to the checkout
FINISH_KEEPS = {"sandwich": "pick up one slice of bread", "grocery": BASKET_PICK}
# the put that ends what a finish keeps: after it the finish keeps no pick
FINISH_ENDS = {"sandwich": "put the bread on top", "grocery": BASKET_PUT}


def kept_by_finish(layout: Layout, obj_id: str) -> bool:
    return (BASKET_PICK if obj_id == "basket" else pick_label(layout, obj_id)) == FINISH_KEEPS.get(layout.domain)


def apply_intent(layout: Layout, intent: dict, done: list[str], base: TaskSpec | None = None) -> tuple[TaskSpec, bool]:
    """(effective task, paused) after the intent's ops, given the commands already carried out;
    ``base``: one of choice_specs (default: the library's own)."""
    spec = base_spec(layout, intent["base"]) if base is None else base
    paused = False
    for op in intent.get("ops", []):
        name = op[0]
        if name == "without":
            ids = select(layout, op[1])
            if not ids:
                raise IntentError(f"nothing here is {op[1]!r}")
            spec = _with_targets(spec, layout, {o: d for o, d in spec.targets.items() if o not in ids})
        elif name == "add":
            ids = select(layout, op[1])
            if not ids:
                raise IntentError(f"nothing here is {op[1]!r}")
            spec = add_targets(spec, layout, ids[:1] if layout.domain == "grocery" else ids)
        elif name == "finish":
            finished = done_objects(layout, done) | {held_object(layout, done)}
            keep = {o: d for o, d in spec.targets.items() if o in finished or kept_by_finish(layout, o)}
            spec = _with_targets(spec, layout, keep)
        elif name == "pause":
            paused = True
        elif name == "resume":
            paused = False
        elif name == "correct_held":
            pass  # the held object is not a target; next_command puts it where it belongs
        else:
            raise IntentError(f"unknown intent op {name!r}")
    return spec, paused


def remaining_steps(layout: Layout, spec: TaskSpec, done: list[str]) -> list[str]:
    """The task's plan labels not yet carried out (a multiset difference: two breads, two slices)."""
    left = collections.Counter(done)
    out = []
    for step in plan(layout, spec):
        if left[step[0]] > 0:
            left[step[0]] -= 1
        else:
            out.append(step[0])
    return out


def next_command(layout: Layout, intent: dict, done: list[str]) -> str:
    """The oracle's next atomic command."""
    return acceptable_commands(layout, intent, done)[0]


def acceptable_commands(layout: Layout, intent: dict, done: list[str]) -> list[str]:
    """Commands consistent with the user's words and the state, the oracle's own choice first. When the
    gripper is empty, picking any remaining object of the current stage is as right as the plan's order,
    and so is the next step of any other choice the words allow (choice_specs) that the picks and puts
    done so far fit (the library's own even when none does)."""
    bases = choice_specs(layout, intent["base"])
    moved = [c for c in done if c.startswith(("pick up", "put "))]

    def fits(base):
        steps = {step[0] for step in plan(layout, apply_intent(layout, intent, done, base)[0])}
        return all(c in steps for c in moved)

    ok = []
    for base in [b for b in bases if len(bases) == 1 or fits(b)] or bases[:1]:
        ok += [c for c in _acceptable(layout, intent, done, base) if c not in ok]
    return ok


def _acceptable(layout: Layout, intent: dict, done: list[str], base: TaskSpec) -> list[str]:
    spec, paused = apply_intent(layout, intent, done, base)
    if paused:
        return [HOME]
    held = held_object(layout, done)
    if held == "basket":
        return [BASKET_PUT]
    if held is not None:
        first_bread = "put the bread on the cutting board" not in done
        return [place_label(layout, held, spec.targets.get(held) or natural_destination(layout, held), first_bread)]
    steps = [s for s in remaining_steps(layout, spec, done) if not s.startswith("put")]
    if not steps:
        return [HOME]
    ok = [steps[0]]
    if steps[0].startswith("pick up") and steps[0] != "pick up one slice of bread":  # bread order matters
        for s in steps[1:]:
            if not s.startswith("pick up") or s in (BASKET_PICK, "pick up one slice of bread"):
                break
            ok.append(s)
    return ok
