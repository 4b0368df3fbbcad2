"""The object catalog: every object kind of the three domains with its shape and semantic attributes.

One source for the scenes (what to build), the expert (how to grasp), the scorer (where it belongs)
and the language side (what "trash", "vegetarian" or "something sweet" means).
"""

from __future__ import annotations

from dataclasses import dataclass, field

COLORS = {
    "red": (0.85, 0.15, 0.12), "orange": (0.95, 0.55, 0.1), "yellow": (0.95, 0.85, 0.15),
    "green": (0.2, 0.7, 0.25), "blue": (0.15, 0.35, 0.85), "purple": (0.55, 0.25, 0.7),
    "white": (0.93, 0.93, 0.9), "black": (0.1, 0.1, 0.1), "brown": (0.5, 0.32, 0.15),
    "pink": (0.95, 0.55, 0.7), "gray": (0.55, 0.55, 0.55), "beige": (0.9, 0.8, 0.6),
}
# "yellowish things" and friends: a color word covers its neighbours
COLOR_FAMILIES = {
    "yellowish": {"yellow", "orange", "beige"}, "reddish": {"red", "pink", "orange"},
    "bluish": {"blue", "purple"}, "greenish": {"green"}, "dark": {"black", "brown", "gray"},
    "white": {"white"},
}


@dataclass(frozen=True)
class ObjectKind:
    name: str                      # what people call it: "paper cup"
    domain: str                    # table_bussing | sandwich | grocery
    category: str                  # bussing: dish | utensil | trash; sandwich: bread | ingredient; grocery: item
    shape: str                     # box | cylinder
    size: tuple                    # MJCF half-sizes: box (x, y, z), cylinder (radius, half-height)
    colors: tuple                  # colors it can have (COLORS keys)
    attributes: frozenset = field(default_factory=frozenset)
    aliases: tuple = ()            # other words for it

    @property
    def half_height(self) -> float:
        return self.size[2] if self.shape == "box" else self.size[1]


def _k(name, domain, category, shape, size, colors, attributes=(), aliases=()):
    return ObjectKind(name, domain, category, shape, tuple(size), tuple(colors), frozenset(attributes), tuple(aliases))


CATALOG: dict[str, ObjectKind] = {k.name: k for k in [
    # --- table bussing: dishes and utensils go in the bussing box, trash in the trash bin ---
    _k("plate", "table_bussing", "dish", "cylinder", (0.055, 0.008), ("white", "blue", "green", "yellow"), {"reusable"}, ("plastic plate",)),
    _k("bowl", "table_bussing", "dish", "cylinder", (0.045, 0.02), ("white", "blue", "red", "yellow"), {"reusable"}, ("plastic bowl",)),
    _k("plastic cup", "table_bussing", "dish", "cylinder", (0.028, 0.04), ("blue", "red", "green", "orange"), {"reusable"}, ("cup", "reusable cup")),
    _k("spoon", "table_bussing", "utensil", "box", (0.06, 0.012, 0.008), ("gray", "white", "black"), {"reusable"}),
    _k("fork", "table_bussing", "utensil", "box", (0.06, 0.013, 0.008), ("gray", "white", "black"), {"reusable"}),
    _k("chopsticks", "table_bussing", "utensil", "box", (0.07, 0.012, 0.008), ("brown", "black", "beige"), {"reusable"}, ("chopstick",)),
    _k("wrapper", "table_bussing", "trash", "box", (0.035, 0.025, 0.006), ("yellow", "red", "purple", "orange"), {"disposable"}, ("candy wrapper",)),
    _k("paper cup", "table_bussing", "trash", "cylinder", (0.028, 0.04), ("white", "beige", "brown"), {"disposable"}),
    _k("napkin", "table_bussing", "trash", "box", (0.04, 0.04, 0.005), ("white", "beige", "pink"), {"disposable"}, ("paper napkin",)),
    _k("take-out container", "table_bussing", "trash", "box", (0.045, 0.035, 0.025), ("white", "brown"), {"disposable"}, ("food container", "take out box")),
    # --- sandwich making: bread and ingredients with dietary attributes ---
    _k("bread", "sandwich", "bread", "box", (0.045, 0.045, 0.008), ("beige",), {"vegetarian", "vegan", "gluten"}, ("slice of bread",)),
    _k("cheese", "sandwich", "ingredient", "box", (0.04, 0.04, 0.004), ("yellow", "orange"), {"vegetarian", "dairy"}),
    _k("ham", "sandwich", "ingredient", "box", (0.042, 0.042, 0.004), ("pink",), {"meat", "pork"}),
    _k("roast beef", "sandwich", "ingredient", "box", (0.042, 0.042, 0.004), ("brown",), {"meat", "beef"}, ("beef",)),
    _k("lettuce", "sandwich", "ingredient", "box", (0.043, 0.043, 0.004), ("green",), {"vegetarian", "vegan", "vegetable"}),
    _k("tomato", "sandwich", "ingredient", "cylinder", (0.035, 0.005), ("red",), {"vegetarian", "vegan", "vegetable"}),
    _k("pickles", "sandwich", "ingredient", "cylinder", (0.03, 0.004), ("green",), {"vegetarian", "vegan", "vegetable"}, ("pickle",)),
    # --- grocery shopping: shelf items ---
    _k("chips", "grocery", "item", "box", (0.035, 0.02, 0.05), ("yellow", "red", "blue"), {"salty", "snack"}, ("bag of chips", "crisps")),
    _k("KitKat", "grocery", "item", "box", (0.035, 0.012, 0.03), ("red",), {"sweet", "chocolate", "snack"}, ("kit kat",)),
    _k("Twix", "grocery", "item", "box", (0.035, 0.012, 0.03), ("gray",), {"sweet", "chocolate", "snack"}),
    _k("Skittles", "grocery", "item", "box", (0.03, 0.012, 0.035), ("purple", "red"), {"sweet", "candy", "snack"}),
    _k("soda", "grocery", "item", "cylinder", (0.025, 0.05), ("red", "blue"), {"drink", "sweet", "fizzy"}, ("can of soda", "coke")),
    _k("water", "grocery", "item", "cylinder", (0.025, 0.06), ("blue",), {"drink"}, ("bottle of water", "water bottle")),
    _k("juice", "grocery", "item", "box", (0.025, 0.025, 0.055), ("orange", "green"), {"drink", "sweet"}, ("juice box", "orange juice")),
]}


def kinds(domain: str, category: str | None = None) -> list[ObjectKind]:
    return [k for k in CATALOG.values() if k.domain == domain and (category is None or k.category == category)]
