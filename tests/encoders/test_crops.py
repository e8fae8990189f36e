from __future__ import annotations

import numpy as np
import torch

from pipeline.preprocess.encoders.base import masks_to_boxes_xywh
from pipeline.preprocess.encoders.crops import (
    CLIP_MEAN,
    CLIP_STD,
    mask_crop,
    mask_crop_reference,
    mask_crops,
    normalize_crops,
)


def _image(h: int = 12, w: int = 16) -> np.ndarray:
    return (np.arange(h * w * 3).reshape(h, w, 3) % 251 + 1).astype(np.uint8)  # no pixel is 0


def test_wide_box_padded_to_square_by_hand():
    img = _image()
    mask = np.zeros((12, 16), bool)
    mask[2:6, 3:9] = True  # 4 rows x 6 cols -> SAM box w = 5, h = 3
    box = masks_to_boxes_xywh(mask[None])[0]
    np.testing.assert_array_equal(box, [3, 2, 5, 3])
    sq = mask_crop(img, mask, box, size=5)  # side max(3, 5) = 5: resize 5 -> 5 is the identity
    expect = np.zeros((5, 5, 3), np.uint8)
    expect[1:4] = img[2:5, 3:8]  # offset (5 - 3) // 2 = 1 row: 1 black row on top, 1 below
    np.testing.assert_array_equal(sq, expect)


def test_odd_difference_puts_extra_padding_bottom_right():
    img = _image()
    box = np.array([0, 0, 6, 3], np.float32)  # 3 rows x 6 cols -> side 6, offset (6 - 3) // 2 = 1
    sq = mask_crop(img, np.ones((12, 16), bool), box, size=6)
    expect = np.zeros((6, 6, 3), np.uint8)
    expect[1:4] = img[0:3, 0:6]  # one black row above, two below
    np.testing.assert_array_equal(sq, expect)
    tall = np.array([1, 1, 2, 5], np.float32)  # 5 rows x 2 cols -> columns offset (5 - 2) // 2 = 1
    sq = mask_crop(img, np.ones((12, 16), bool), tall, size=5)
    expect = np.zeros((5, 5, 3), np.uint8)
    expect[:, 1:3] = img[1:6, 1:3]
    np.testing.assert_array_equal(sq, expect)


def test_outside_mask_is_black_and_fast_equals_langsplat():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (40, 50, 3)).astype(np.uint8)
    masks = np.zeros((6, 40, 50), bool)
    for i in range(6):
        y0, x0 = rng.integers(0, 30), rng.integers(0, 40)
        masks[i, y0:y0 + rng.integers(2, 30), x0:x0 + rng.integers(2, 40)] = True
        masks[i] &= rng.random((40, 50)) > 0.2
    boxes = masks_to_boxes_xywh(masks)
    crops = mask_crops(img, masks, boxes)
    assert crops.shape == (6, 224, 224, 3) and crops.dtype == np.uint8
    for i in range(6):
        np.testing.assert_array_equal(crops[i], mask_crop_reference(img, masks[i], boxes[i]))
    np.testing.assert_array_equal(mask_crops(img, masks, boxes, workers=3), crops)
    one = np.zeros((40, 50), bool)
    one[5, 5] = True  # a 1-pixel mask has a 0x0 SAM box: black crop instead of LangSplat's cv2 error
    assert not mask_crop(img, one, masks_to_boxes_xywh(one[None])[0]).any()


def test_normalize_constants_and_layout():
    crops = np.full((2, 4, 4, 3), 255, np.uint8)
    crops[1] = 0
    x = normalize_crops(crops)
    assert x.shape == (2, 3, 4, 4) and x.dtype == torch.float32
    for c in range(3):
        assert torch.allclose(x[0, c], torch.tensor((1 - CLIP_MEAN[c]) / CLIP_STD[c]))
        assert torch.allclose(x[1, c], torch.tensor(-CLIP_MEAN[c] / CLIP_STD[c]))
    xf = normalize_crops(crops.astype(np.float32) / 255)  # float input is taken as already /255
    assert torch.allclose(x, xf)
