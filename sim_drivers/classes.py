"""The one class list of the simulator's datasets, shared by every profile.

A model trained on the simulator can learn the classes of all profiles at once, and
datasets exported from different profiles can be merged, only if a class has the same
index everywhere. :data:`CLASSES` is that global list (YOLO label index = position in
it; COCO ``category_id`` = index + 1, since COCO ids are 1-based by convention) and
:data:`PROFILE_CLASSES` says which of them each profile's ground truth uses.

Classes are only ever appended: renumbering would silently break every dataset and
model made before.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

#: every class of every profile; a class's YOLO index is its position here
CLASSES: tuple[str, ...] = (
    "tea_Y",
    "tea_I",
    "tea_V",
    "marigold",
    "snapdragon",
    "pansy",
    "corn_leaf",
)

#: the classes each profile's ground truth can give a target (``class_name``)
PROFILE_CLASSES: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "tea": ("tea_Y", "tea_I", "tea_V"),
        "flower": ("marigold", "snapdragon", "pansy"),
        "corn": ("corn_leaf",),
        "board": (),  # a calibration board: nothing to label, so never exported
    }
)

_INDEX = {name: i for i, name in enumerate(CLASSES)}


def class_index(name: str) -> int:
    """The global (YOLO) index of class ``name``; ``KeyError`` naming the known ones."""
    try:
        return _INDEX[name]
    except KeyError:
        raise KeyError(
            f"class {name!r} is not in sim_drivers.classes.CLASSES ({', '.join(CLASSES)}); append it there"
        ) from None


def coco_category_id(name: str) -> int:
    """The COCO ``category_id`` of class ``name``: its global index + 1."""
    return class_index(name) + 1


def coco_categories() -> list[dict]:
    """COCO ``categories`` for every class: ``{"id", "name", "supercategory"}``, the
    supercategory being the profile the class belongs to."""
    profile_of = {c: p for p, names in PROFILE_CLASSES.items() for c in names}
    return [
        {"id": coco_category_id(name), "name": name, "supercategory": profile_of.get(name, "")}
        for name in CLASSES
    ]
