"""pipeline.metrics.points: ScanNet-style mIoU / mAcc over GT-present classes, as OpenGaussian computes them."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.errors import InputError
from pipeline.metrics.points import (
    average,
    ignore_points,
    low_opacity,
    point_metrics,
    point_metrics_reference,
    predict_by_cosine,
)


def test_hand_computed_and_absent_classes_ignored():
    gt = np.array([1, 1, 2, 2, 0, 0, 3])
    pred = np.array([1, 2, 2, 2, 3, 1, 3])  # points 4, 5 are unlabelled: their predictions never count
    m = point_metrics(pred, gt, n_classes=4)  # class 4 absent from the GT
    np.testing.assert_allclose(m.ious, [1 / 2, 2 / 3, 1.0, 0.0])
    np.testing.assert_array_equal(m.present, [True, True, True, False])
    assert m.miou == pytest.approx((0.5 + 2 / 3 + 1.0) / 3)      # not /4 (= 0.5417) with the absent class
    assert m.macc == pytest.approx((0.5 + 1.0 + 1.0) / 3)
    assert m.oacc == pytest.approx(4 / 5)
    assert m.n_valid == 5 and np.isnan(m.accs[3])
    d = m.as_dict(["a", "b", "c", "d"])
    assert set(d["per_class"]) == {"a", "b", "c"}


def test_predicting_an_absent_class_costs_the_present_ones_only():
    gt = np.array([1, 1, 1, 1])
    m = point_metrics(np.array([1, 1, 2, 2]), gt, n_classes=2)
    assert m.miou == pytest.approx(0.5) and m.macc == pytest.approx(0.5)  # class 2 (IoU 0) is not averaged


def test_equals_reference_loop_on_random_labels():
    rng = np.random.default_rng(0)
    for k in (3, 10, 19):
        gt = rng.integers(0, k + 1, size=500)
        gt[gt == 2] = 0  # make one class absent
        pred = rng.integers(0, k + 1, size=500)
        m = point_metrics(pred, gt, k)
        ref = point_metrics_reference(pred, gt, k)
        assert (m.miou, m.macc, m.oacc) == pytest.approx(ref, abs=1e-12)


def test_opacity_filter_and_ignore():
    logits = np.log(np.array([0.05, 0.2, 0.9]) / (1 - np.array([0.05, 0.2, 0.9])))
    np.testing.assert_array_equal(low_opacity(logits), [True, False, False])
    np.testing.assert_array_equal(low_opacity(np.array([0.05, 0.2, 0.9]), is_logit=False), [True, False, False])
    np.testing.assert_array_equal(low_opacity(np.array([-1e4, 1e4], dtype=np.float32)), [True, False])
    gt = np.array([3, 2, 1])
    np.testing.assert_array_equal(ignore_points(gt, low_opacity(logits)), [0, 2, 1])
    assert gt[0] == 3  # not modified in place
    with pytest.raises(InputError):
        ignore_points(gt, np.array([True]))


def test_predict_by_cosine():
    text = np.array([[1.0, 0.0], [0.0, 1.0]])
    feats = np.array([[0.9, 0.1], [0.2, 3.0], [0.0, 0.0]])
    np.testing.assert_array_equal(predict_by_cosine(feats, text), [1, 2, 1])  # zero feature -> first class


def test_errors_and_average():
    with pytest.raises(InputError):
        point_metrics(np.array([1, 2]), np.array([1]), 2)
    with pytest.raises(ValueError):
        point_metrics(np.array([1]), np.array([5]), 2)
    a = point_metrics(np.array([1, 1]), np.array([1, 1]), 1)
    b = point_metrics(np.array([1, 0]), np.array([1, 1]), 1)
    assert average([a, b]) == pytest.approx((0.75, 0.75))
    assert np.isnan(point_metrics(np.array([1]), np.array([0]), 1).miou)
