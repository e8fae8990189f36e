"""Class lists for point metrics: NYU40 names, the ScanNet 19/15/10 subsets, and a scene's own classes.

Ids and names as in OpenGaussian scripts/eval_scannet.py (reference/eval3d_protocol.md §2.2): queries use the NYU40
name dict, so id 28 is "showercurtain" (one word) and 24 is "refrigerator". A `ClassList` maps raw label ids to
1..K (position in the list + 1) and everything else to 0 = ignore.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.core.errors import InputError

NYU40: dict[int, str] = {
    0: "unlabeled", 1: "wall", 2: "floor", 3: "cabinet", 4: "bed", 5: "chair",
    6: "sofa", 7: "table", 8: "door", 9: "window", 10: "bookshelf",
    11: "picture", 12: "counter", 13: "blinds", 14: "desk", 15: "shelves",
    16: "curtain", 17: "dresser", 18: "pillow", 19: "mirror", 20: "floormat",
    21: "clothes", 22: "ceiling", 23: "books", 24: "refrigerator", 25: "television",
    26: "paper", 27: "towel", 28: "showercurtain", 29: "box", 30: "whiteboard",
    31: "person", 32: "nightstand", 33: "toilet", 34: "sink", 35: "lamp",
    36: "bathtub", 37: "bag", 38: "otherstructure", 39: "otherfurniture", 40: "otherprop",
}

SCANNET19_IDS: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36)
SCANNET15_IDS: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 14, 16, 33, 34)
SCANNET10_IDS: tuple[int, ...] = (1, 2, 4, 5, 6, 7, 8, 9, 10, 33)
_SCANNET = {19: SCANNET19_IDS, 15: SCANNET15_IDS, 10: SCANNET10_IDS}


@dataclass(frozen=True)
class ClassList:
    """K target classes: raw label id and query text of each; predicted label k (1..K) means names[k-1]."""

    name: str
    ids: tuple[int, ...]
    names: tuple[str, ...]

    def __post_init__(self) -> None:
        if len(self.ids) != len(self.names):
            raise ValueError(f"class list {self.name!r}: {len(self.ids)} ids but {len(self.names)} names")
        if len(set(self.ids)) != len(self.ids):
            raise InputError(f"class list {self.name!r}: ids: duplicate ids {sorted(self.ids)}")
        if any(i <= 0 for i in self.ids):
            raise InputError(f"class list {self.name!r}: ids: 0 is reserved for 'ignore', ids must be > 0")

    @property
    def n_classes(self) -> int:
        return len(self.ids)

    def remap(self, labels: np.ndarray) -> np.ndarray:
        """Raw label ids [P] -> int64 [P]: index in `ids` + 1, anything else (0, other classes) -> 0."""
        return remap_labels(labels, self.ids)


def remap_labels(labels: np.ndarray, target_ids: Sequence[int]) -> np.ndarray:
    lab = np.asarray(labels).astype(np.int64)
    out = np.zeros_like(lab)
    for k, raw in enumerate(target_ids):
        out[lab == raw] = k + 1
    return out


def scannet_classes(n: int) -> ClassList:
    """The 19-, 15- or 10-class ScanNet list, queried with NYU40 names."""
    if n not in _SCANNET:
        raise InputError(f"ScanNet class count {n}: expected one of {sorted(_SCANNET)}")
    ids = _SCANNET[n]
    return ClassList(f"scannet{n}", ids, tuple(NYU40[i] for i in ids))


def scene_classes(objects: Sequence[tuple[int, str]], name: str = "scene") -> ClassList:
    """A scene's own classes from (id, name) pairs, e.g. oracle/objects.json; kept in the given order."""
    objs = list(objects)
    if not objs:
        raise InputError(f"class list {name!r}: no classes")
    return ClassList(name, tuple(int(i) for i, _ in objs), tuple(str(n) for _, n in objs))
