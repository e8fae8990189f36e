from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.preprocess.encoders.nms import langsplat_mask_nms, langsplat_mask_nms_reference, mask_intersections


def _masks(rng: np.random.Generator, n: int, h: int = 24, w: int = 32) -> np.ndarray:
    """Rectangles and blobs, plus exact duplicates and masks nested inside others."""
    out = np.zeros((n, h, w), bool)
    for i in range(n):
        kind = rng.integers(4)
        if kind == 0 and i > 0:  # duplicate of an earlier mask, maybe with a few pixels flipped
            out[i] = out[rng.integers(i)]
            if rng.random() < 0.5:
                out[i, rng.integers(h), rng.integers(w)] ^= True
        elif kind == 1 and i > 0:  # nested: a sub-rectangle of an earlier mask
            src = out[rng.integers(i)]
            ys, xs = np.nonzero(src)
            if len(ys):
                y0, x0 = ys.min(), xs.min()
                out[i, y0:y0 + max(1, (ys.max() - y0) // 2), x0:x0 + max(1, (xs.max() - x0) // 2)] = True
                out[i] &= src if rng.random() < 0.7 else True
        else:
            y0, x0 = rng.integers(0, h - 1), rng.integers(0, w - 1)
            out[i, y0:y0 + rng.integers(1, h), x0:x0 + rng.integers(1, w)] = True
            if kind == 3:
                out[i] &= rng.random((h, w)) > 0.3
    return out


@pytest.mark.parametrize("seed", range(12))
def test_vectorised_equals_reference_on_random_masks(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 28))
    m = _masks(rng, n)
    if seed % 3 == 0:  # ties in score
        scores = rng.choice([0.6, 0.75, 0.9], size=n)
    else:
        scores = rng.uniform(0.5, 1.0, size=n)
    for thr in [(0.8, 0.7, 0.5), (0.5, 0.0, 0.2), (0.95, 0.6, 0.9)]:
        fast = langsplat_mask_nms(m, scores, *thr)
        ref = langsplat_mask_nms_reference(m, scores, *thr)
        np.testing.assert_array_equal(fast, ref)
        assert (np.diff(fast) > 0).all()  # original order


def test_rules_by_hand():
    m = np.zeros((5, 20, 20), bool)
    m[0, :10, :10] = True  # big
    m[1, :10, :10] = True
    m[1, 0, 0] = False  # near-duplicate of 0 (IoU 0.99), lower score -> dropped
    m[2, 2:5, 2:5] = True  # nested in 0 (9 px in 100) -> dropped whatever its rank
    m[3, 12:20, 12:20] = True  # separate, but score <= 0.7 -> dropped
    m[4, 12:20, 0:8] = True  # separate, kept
    scores = np.array([0.9, 0.8, 0.95, 0.7, 0.75])
    np.testing.assert_array_equal(langsplat_mask_nms(m, scores), [0, 4])
    np.testing.assert_array_equal(langsplat_mask_nms_reference(m, scores), [0, 4])


def test_suppression_is_not_greedy():
    """LangSplat drops j when ANY higher-ranked mask overlaps it > iou_thr, even one that was itself dropped."""
    m = np.zeros((3, 10, 10), bool)
    m[0, :, :5] = True
    m[1, :, :6] = True  # IoU(0,1) = 5/6 > 0.8
    m[2, :, :7] = True  # IoU(1,2) = 6/7 > 0.8, IoU(0,2) = 5/7 < 0.8
    scores = np.array([0.9, 0.85, 0.8])
    np.testing.assert_array_equal(langsplat_mask_nms(m, scores), [0])


def test_empty_inputs_and_everything_filtered():
    assert langsplat_mask_nms(np.zeros((0, 4, 4), bool), np.zeros(0)).shape == (0,)
    m = np.ones((3, 4, 4), bool)
    low = np.array([0.1, 0.2, 0.3])  # LangSplat raised IndexError here
    assert langsplat_mask_nms(m, low).shape == (0,)
    assert langsplat_mask_nms_reference(m, low).shape == (0,)
    z = np.zeros((2, 4, 4), bool)  # empty masks are dropped (LangSplat: 0/0 IoU)
    assert langsplat_mask_nms(z, np.array([0.9, 0.9])).shape == (0,)


def test_intersections_exact_and_chunk_invariant():
    rng = np.random.default_rng(3)
    m = torch.as_tensor(rng.random((9, 1000)) > 0.4)
    ref = (m[:, None, :] & m[None, :, :]).sum(-1)
    np.testing.assert_array_equal(mask_intersections(m).numpy(), ref.numpy())
    np.testing.assert_array_equal(mask_intersections(m, max_chunk_bytes=4 * 9 * 7).numpy(), ref.numpy())


@pytest.mark.gpu
def test_cuda_equals_cpu():
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    rng = np.random.default_rng(5)
    m = _masks(rng, 40, 96, 128)
    s = rng.uniform(0.5, 1.0, 40)
    np.testing.assert_array_equal(langsplat_mask_nms(m, s, device="cuda"), langsplat_mask_nms(m, s, device="cpu"))
