"""pipeline.metrics.classes: NYU40 names, ScanNet 19/15/10 lists, remap, scene class lists."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.errors import InputError
from pipeline.metrics.classes import NYU40, ClassList, remap_labels, scannet_classes, scene_classes


def test_nyu40_names():
    assert sorted(NYU40) == list(range(41))
    assert NYU40[28] == "showercurtain" and NYU40[24] == "refrigerator" and NYU40[20] == "floormat"
    assert NYU40[39] == "otherfurniture" and NYU40[40] == "otherprop"


def test_scannet_lists():
    c19, c15, c10 = scannet_classes(19), scannet_classes(15), scannet_classes(10)
    assert c19.ids == (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36)
    assert c15.ids == (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 14, 16, 33, 34)
    assert c10.ids == (1, 2, 4, 5, 6, 7, 8, 9, 10, 33)
    assert (c19.n_classes, c15.n_classes, c10.n_classes) == (19, 15, 10)
    assert c19.names[15] == "showercurtain" and c10.names[-1] == "toilet"
    with pytest.raises(InputError):
        scannet_classes(20)


def test_remap_index_plus_one_else_zero():
    raw = np.array([0, 1, 13, 28, 36, 39, 40, 3])
    np.testing.assert_array_equal(scannet_classes(19).remap(raw), [0, 1, 0, 16, 19, 0, 0, 3])
    np.testing.assert_array_equal(scannet_classes(10).remap(raw), [0, 1, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(remap_labels(np.array([5, 7, 9]), (9, 5)), [2, 0, 1])


def test_scene_classes():
    c = scene_classes([(3, "red apple"), (1, "green apple")], name="demo")
    assert c.names == ("red apple", "green apple") and c.ids == (3, 1)
    np.testing.assert_array_equal(c.remap(np.array([0, 1, 2, 3])), [0, 2, 0, 1])
    with pytest.raises(InputError):
        scene_classes([(1, "a"), (1, "b")])
    with pytest.raises(InputError):
        ClassList("x", (0,), ("background",))
    with pytest.raises(InputError):
        scene_classes([])
