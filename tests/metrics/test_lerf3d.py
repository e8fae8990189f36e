"""pipeline.metrics.lerf3d: OpenGaussian-style 3D selection IoU, mIoU and strict Acc@0.25 / Acc@0.5."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.errors import InputError
from pipeline.metrics.lerf3d import alpha_to_mask, evaluate_query_3d, iou_3d, jpeg_roundtrip, summarize


def _mask(h: int, w: int, pixels: list[tuple[int, int]]) -> np.ndarray:
    m = np.zeros((h, w), dtype=bool)
    for y, x in pixels:
        m[y, x] = True
    return m


def test_iou_hand_cases():
    gt = _mask(4, 4, [(0, 0), (0, 1), (1, 0), (1, 1)])
    assert iou_3d(gt, gt) == 1.0
    assert iou_3d(_mask(4, 4, [(0, 0)]), gt) == 0.25                       # 1 / 4
    assert iou_3d(_mask(4, 4, [(0, 0), (3, 3)]), gt) == pytest.approx(1 / 5)
    assert iou_3d(None, gt) == 0.0                                         # missing prediction
    assert iou_3d(np.zeros((4, 4)), np.zeros((4, 4))) == 0.0               # empty union
    with pytest.raises(InputError):
        iou_3d(np.zeros((4, 5)), gt)


def test_acc_at_025_is_strict():
    gt = _mask(4, 4, [(0, 0), (0, 1), (1, 0), (1, 1)])
    res = [evaluate_query_3d(_mask(4, 4, [(0, 0)]), gt, "f1", "a"),           # IoU exactly 0.25: not a hit
           evaluate_query_3d(_mask(4, 4, [(0, 0), (0, 1)]), gt, "f1", "b"),   # 0.5: hit @0.25, not @0.5
           evaluate_query_3d(gt, gt, "f2", "a"),                              # 1.0
           evaluate_query_3d(None, gt, "f2", "c")]                            # missing: 0, still counted
    s = summarize(res)
    assert s.n_pairs == 4 and s.n_missing == 1
    assert s.miou == pytest.approx((0.25 + 0.5 + 1.0 + 0.0) / 4)
    assert s.acc_25 == pytest.approx(2 / 4)
    assert s.acc_50 == pytest.approx(1 / 4)
    assert s.as_dict()["acc_25"] == s.acc_25
    with pytest.raises(InputError):
        summarize([])


def test_alpha_threshold_is_strict():
    a = np.array([[0.7, 0.7001], [0.1, 1.0]], dtype=np.float32)
    np.testing.assert_array_equal(alpha_to_mask(a), [[False, True], [False, True]])
    np.testing.assert_array_equal(alpha_to_mask(a[..., None]), alpha_to_mask(a))


def test_jpeg_roundtrip_is_close_but_not_identical_to_the_polygon_mask():
    m = np.zeros((64, 80), dtype=bool)
    m[10:40, 15:61] = True
    r = jpeg_roundtrip(m)
    assert r.shape == m.shape and r.dtype == bool
    assert iou_3d(r, m) > 0.95
    assert r[20:30, 25:50].all() and not r[50:, :].any()
