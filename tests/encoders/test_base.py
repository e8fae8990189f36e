from __future__ import annotations

import numpy as np
import torch
from segment_anything.utils.amg import batched_mask_to_box, box_xyxy_to_xywh

from pipeline.preprocess.encoders.base import LevelMasks, masks_to_boxes_xywh, segmap, segmap_reference


def _random_level(rng: np.random.Generator, n: int, h: int = 20, w: int = 30) -> LevelMasks:
    masks = np.zeros((n, h, w), bool)
    for i in range(n):
        y0, x0 = rng.integers(0, h - 2), rng.integers(0, w - 2)
        masks[i, y0:y0 + rng.integers(1, h), x0:x0 + rng.integers(1, w)] = True
    masks &= rng.random(masks.shape) > 0.1
    return LevelMasks(masks, masks_to_boxes_xywh(masks), np.ones(n, np.float32))


def test_segmap_matches_langsplat_loop_later_masks_win():
    rng = np.random.default_rng(0)
    for n in (1, 2, 7):
        lv = _random_level(rng, n)
        got = segmap(lv)
        assert got.dtype == np.int32 and got.shape == (20, 30)
        np.testing.assert_array_equal(got, segmap_reference(lv))
    m = np.zeros((2, 4, 4), bool)
    m[0, :2] = True
    m[1, 1:3] = True
    got = segmap(LevelMasks(m, masks_to_boxes_xywh(m), np.ones(2, np.float32)))
    np.testing.assert_array_equal(got[:, 0], [0, 1, 1, -1])  # row 1 overlaps: mask 1 painted last


def test_empty_level_segmap_is_all_minus_one():
    lv = LevelMasks.empty(5, 6)
    assert len(lv) == 0 and lv.hw == (5, 6)
    seg = segmap(lv)
    assert seg.dtype == np.int32 and (seg == -1).all() and seg.shape == (5, 6)


def test_boxes_follow_sam_convention():
    rng = np.random.default_rng(1)
    lv = _random_level(rng, 6)
    masks = np.concatenate([lv.masks, np.zeros((1, 20, 30), bool)])  # + an empty mask
    ref = np.stack([box_xyxy_to_xywh(b).numpy() for b in batched_mask_to_box(torch.as_tensor(masks))])
    np.testing.assert_array_equal(masks_to_boxes_xywh(masks), ref.astype(np.float32))
    one = np.zeros((1, 5, 5), bool)
    one[0, 1:4, 2] = True
    np.testing.assert_array_equal(masks_to_boxes_xywh(one)[0], [2, 1, 0, 2])  # w = x_max - x_min = 0
