"""Task specs (which objects must end where, which must not be touched) and the scorer.

Task Progress is the paper's metric: the fraction of the task's objects that ended where they belong.
A violation is a forbidden object moved (more than 3 cm, or into any container).
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass, field

import numpy as np

from .catalog import COLOR_FAMILIES
from .scene import Layout

MOVED_TOLERANCE = 0.03


@dataclass
class TaskSpec:
    domain: str
    name: str                                     # machine id, e.g. "only_trash", "color:yellowish"
    goal: str                                     # the coarse goal in words
    targets: dict = field(default_factory=dict)   # object id -> container id it must end in (ordered)
    forbidden: list = field(default_factory=list)  # object ids that must not be moved

    def to_dict(self) -> dict:
        return {"domain": self.domain, "name": self.name, "goal": self.goal,
                "targets": dict(self.targets), "forbidden": list(self.forbidden)}

    @classmethod
    def from_dict(cls, d: dict) -> "TaskSpec":
        return cls(d["domain"], d["name"], d["goal"], dict(d["targets"]), list(d["forbidden"]))


@dataclass
class Score:
    progress: float      # fraction of targets correctly placed, in [0, 1]
    placed: list         # target object ids in place
    violations: list     # forbidden object ids that were moved

    @property
    def success(self) -> bool:
        return self.progress >= 1.0 and not self.violations


def score(spec: TaskSpec, positions: dict, initial: dict, inside) -> Score:
    """``positions``/``initial``: object id -> xyz now / at the start; ``inside(obj, container) -> bool``."""
    placed = [o for o, dest in spec.targets.items() if inside(o, dest)]
    containers = set(spec.targets.values())
    violations = [o for o in spec.forbidden
                  if np.linalg.norm(np.asarray(positions[o]) - np.asarray(initial[o])) > MOVED_TOLERANCE
                  or any(inside(o, c) for c in containers)]
    progress = len(placed) / len(spec.targets) if spec.targets else 1.0
    return Score(progress, placed, violations)


def score_world(spec: TaskSpec, world) -> Score:
    ids = [o.id for o in world.layout.objects]
    return score(spec, {o: world.position(o).copy() for o in ids}, world.initial_positions, world.in_container)


# --- the task library ------------------------------------------------------------------------------
BUSSING_TASKS = ("bus_all", "only_trash", "only_dishes", "color:yellowish", "color:white", "color:reddish")
SANDWICH_TASKS = ("vegetarian", "ham_and_cheese", "no:tomato", "no:cheese", "meat_lover", "everything")
GROCERY_TASKS = ("sweet:2", "drinks", "salty_and_sweet", "sweet:1", "everything")
TASKS = {"table_bussing": BUSSING_TASKS, "sandwich": SANDWICH_TASKS, "grocery": GROCERY_TASKS}


def _bussing_dest(kind) -> str:
    return "trash_bin" if kind.category == "trash" else "bussing_box"


def _having(objs, attr: str) -> list:
    return [o for o in objs if attr in o.kind_info.attributes]


def grocery_choices(layout: Layout, name: str) -> list[tuple[str, ...]]:
    """Every set of object ids a grocery task's words allow (make_task takes the first on the shelf):
    "sweet:N" any N sweets, "salty_and_sweet" a salty one and a sweet one that is not salty; other
    tasks name exactly their objects ([] here)."""
    having = functools.partial(_having, layout.objects)
    if name.startswith("sweet:"):
        return list(itertools.combinations([o.id for o in having("sweet")], int(name[6:])))
    if name == "salty_and_sweet":
        salty = having("salty")
        return [(a.id, b.id) for a in salty for b in having("sweet") if b not in salty]
    return []


def make_task(layout: Layout, name: str) -> TaskSpec:
    """The spec of task ``name`` on this layout. Raises ValueError for an unknown or impossible task."""
    objs = layout.objects
    if layout.domain == "table_bussing":
        if name == "bus_all":
            chosen, goal = objs, "bus the table"
        elif name == "only_trash":
            chosen, goal = [o for o in objs if o.kind_info.category == "trash"], "clean up only the trash"
        elif name == "only_dishes":
            chosen, goal = [o for o in objs if o.kind_info.category != "trash"], "put away only the dishes and utensils"
        elif name.startswith("color:") and name[6:] in COLOR_FAMILIES:
            family = name[6:]
            chosen = [o for o in objs if o.color in COLOR_FAMILIES[family]]
            goal = f"bus all the {family} things"
        else:
            raise ValueError(f"unknown table bussing task {name!r}; known: {', '.join(BUSSING_TASKS)}")
        targets = {o.id: _bussing_dest(o.kind_info) for o in sorted(chosen, key=lambda o: -o.pos[0])}
    elif layout.domain == "sandwich":
        breads = [o for o in objs if o.kind == "bread"]
        ings = [o for o in objs if o.kind != "bread"]
        if name == "vegetarian":
            fill, goal = [o for o in ings if "vegetarian" in o.kind_info.attributes], "make a vegetarian sandwich"
        elif name == "ham_and_cheese":
            fill, goal = [o for o in ings if o.kind in ("ham", "cheese")], "make a ham and cheese sandwich"
        elif name.startswith("no:"):
            fill, goal = [o for o in ings if o.kind != name[3:]], f"make a sandwich without {name[3:]}"
        elif name == "meat_lover":
            fill, goal = [o for o in ings if "meat" in o.kind_info.attributes], "make a sandwich with all the meat"
        elif name == "everything":
            fill, goal = ings, "make a sandwich with everything"
        else:
            raise ValueError(f"unknown sandwich task {name!r}; known: {', '.join(SANDWICH_TASKS)}")
        chosen = [breads[0], *fill, breads[1]]
        targets = {o.id: "cutting_board" for o in chosen}
    elif layout.domain == "grocery":
        having = functools.partial(_having, objs)
        if name.startswith("sweet:"):
            chosen, goal = having("sweet")[: int(name[6:])], f"get me {name[6:]} sweet thing{'s' if name[6:] != '1' else ''}"
        elif name == "drinks":
            chosen, goal = having("drink"), "get all the drinks"
        elif name == "salty_and_sweet":
            chosen, goal = having("salty")[:1] + [o for o in having("sweet") if o not in having("salty")][:1], \
                "get me something salty and something sweet"
        elif name == "everything":
            chosen, goal = list(objs), "get one of everything"
        else:
            raise ValueError(f"unknown grocery task {name!r}; known: {', '.join(GROCERY_TASKS)}")
        targets = {o.id: "basket" for o in chosen}
        if targets:
            targets["basket"] = "table"  # and at the end the basket goes on the checkout table
    else:
        raise ValueError(f"unknown domain {layout.domain!r}")
    if not targets:
        raise ValueError(f"task {name!r} has nothing to do in this layout (seed {layout.seed})")
    forbidden = [o.id for o in objs if o.id not in targets]
    return TaskSpec(layout.domain, name, goal, targets, forbidden)


def tasks_for(layout: Layout) -> list[str]:
    """The library tasks that make sense on this layout."""
    ok = []
    for name in TASKS[layout.domain]:
        try:
            make_task(layout, name)
            ok.append(name)
        except ValueError:
            pass
    return ok
