"""Semantic classes of the Argoverse 2 scene flow challenge: the categories and the meta-classes
the challenge metric averages over.

Class ids in sfl are the challenge's own (its evaluator's category map): ``-1`` is background,
``0..29`` the Argoverse 2 annotation categories in alphabetical order. Argoverse 2's own label
files (``flow_labels.feather``, the derived pair npz) number the same categories from 1 with
0 for "none"; the readers shift them (:func:`from_av2_label_ids`).

Meta-classes (what a class score is reported for): BACKGROUND, CAR, PEDESTRIAN, WHEELED_VRU,
OTHER_VEHICLES. Road signs and barriers (and ANIMAL, DOG) belong to none and are not scored:
their labels move with the objects they are fixed to (a stop sign on a school bus).
"""

from __future__ import annotations

import numpy as np

AV2_CATEGORIES: dict[int, str] = {
    -1: "BACKGROUND", 0: "ANIMAL", 1: "ARTICULATED_BUS", 2: "BICYCLE", 3: "BICYCLIST", 4: "BOLLARD",
    5: "BOX_TRUCK", 6: "BUS", 7: "CONSTRUCTION_BARREL", 8: "CONSTRUCTION_CONE", 9: "DOG", 10: "LARGE_VEHICLE",
    11: "MESSAGE_BOARD_TRAILER", 12: "MOBILE_PEDESTRIAN_CROSSING_SIGN", 13: "MOTORCYCLE", 14: "MOTORCYCLIST",
    15: "OFFICIAL_SIGNALER", 16: "PEDESTRIAN", 17: "RAILED_VEHICLE", 18: "REGULAR_VEHICLE", 19: "SCHOOL_BUS",
    20: "SIGN", 21: "STOP_SIGN", 22: "STROLLER", 23: "TRAFFIC_LIGHT_TRAILER", 24: "TRUCK", 25: "TRUCK_CAB",
    26: "VEHICULAR_TRAILER", 27: "WHEELCHAIR", 28: "WHEELED_DEVICE", 29: "WHEELED_RIDER",
}
"""Class id -> Argoverse 2 category name (the challenge evaluator's ids; -1 = background)."""
AV2_CATEGORY_IDS: dict[str, int] = {name: i for i, name in AV2_CATEGORIES.items()}
"""Category name -> class id."""

META_CLASSES: dict[str, tuple[str, ...]] = {
    "BACKGROUND": ("BACKGROUND",),
    "CAR": ("REGULAR_VEHICLE",),
    "OTHER_VEHICLES": ("ARTICULATED_BUS", "BOX_TRUCK", "BUS", "LARGE_VEHICLE", "RAILED_VEHICLE", "SCHOOL_BUS",
                       "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER"),
    "PEDESTRIAN": ("OFFICIAL_SIGNALER", "PEDESTRIAN", "STROLLER", "WHEELCHAIR"),
    "WHEELED_VRU": ("BICYCLE", "BICYCLIST", "MOTORCYCLE", "MOTORCYCLIST", "WHEELED_DEVICE", "WHEELED_RIDER"),
}
"""The meta-classes of the bucketed metric, in the evaluator's (alphabetical) order, and their categories."""
FOREGROUND_META: tuple[str, ...] = ("CAR", "OTHER_VEHICLES", "PEDESTRIAN", "WHEELED_VRU")
"""The meta-classes the mean dynamic error averages over."""
THREEWAY_META: dict[str, tuple[str, ...]] = {
    "BACKGROUND": ("BACKGROUND",),
    "FOREGROUND": tuple(c for m in FOREGROUND_META for c in META_CLASSES[m]),
}
"""The two meta-classes of the three-way EPE."""


def _lookup(groups: dict[str, tuple[str, ...]]) -> np.ndarray:
    """(31,) int: the index in ``groups`` of class id ``c`` at position ``c + 1`` (-1 = unscored)."""
    out = np.full(len(AV2_CATEGORIES), -1, dtype=np.int64)
    for g, names in enumerate(groups.values()):
        for name in names:
            out[AV2_CATEGORY_IDS[name] + 1] = g
    return out


_META_OF = _lookup(META_CLASSES)
_THREEWAY_OF = _lookup(THREEWAY_META)


def _group_of(classes: np.ndarray, table: np.ndarray) -> np.ndarray:
    c = np.asarray(classes)
    if c.ndim != 1 or c.dtype.kind not in "iu":
        raise ValueError(f"classes must be a 1-D integer array of class ids, got {c.dtype} {c.shape}")
    known = (c >= -1) & (c < len(AV2_CATEGORIES) - 1)
    return np.where(known, table[np.where(known, c, -1) + 1], -1)


def meta_class_index(classes: np.ndarray) -> np.ndarray:
    """The meta-class of each row, as an index into :data:`META_CLASSES` (-1 = not scored).

    classes: (N,) int class ids (:data:`AV2_CATEGORIES`); ids outside the table are not scored.
    """
    return _group_of(classes, _META_OF)


def threeway_index(classes: np.ndarray) -> np.ndarray:
    """The three-way group of each row: 0 BACKGROUND, 1 FOREGROUND, -1 not scored."""
    return _group_of(classes, _THREEWAY_OF)


def from_av2_label_ids(ids: np.ndarray) -> np.ndarray:
    """Argoverse 2 label-file class ids (0 = none, 1..30 the categories) -> sfl's (-1, 0..29), int32."""
    out = np.asarray(ids).astype(np.int32) - 1
    return out
