"""pipeline.metrics.lerf2d against hand-computed cases, direct filters, and the peers' code replayed literally."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from pipeline.core.errors import InputError
from pipeline.metrics import lerf2d as L
from pipeline.scene.labels import CategoryGT, FrameLabels

# ---------------------------------------------------------------------------------------------- filters

@pytest.mark.parametrize("protocol", L.PROTOCOLS)
@pytest.mark.parametrize("shape", [(37, 41), (9, 11), (64, 50)])
def test_box_filter_equals_direct_windows_including_borders(protocol, shape):
    r = np.random.default_rng(sum(shape)).random(shape).astype(np.float32)
    fast = L.box_filter(r, protocol)
    ref = L.box_filter_reference(r, protocol)
    assert fast.dtype == np.float32 and fast.shape == shape
    np.testing.assert_allclose(fast, ref, atol=1e-6, rtol=0)
    # smoothing = 0.5 * (box + r)
    np.testing.assert_allclose(L.smooth_relevancy(r, protocol), 0.5 * (ref + r), atol=1e-6, rtol=0)


def test_box_filter_border_conventions_differ_as_documented():
    # a ramp along x: reflect-101 (V1) and clipped windows (V2) give different values at the left border
    r = np.tile(np.arange(40, dtype=np.float32), (35, 1))
    v1, v2 = L.box_filter(r, "langsplat"), L.box_filter(r, "langsplatv2")
    # V2 at x=0: mean of 0..14 = 7; V1 at x=0: window x-15..x+14 reflected: values 15..1, 0..14 -> mean 7.5
    assert v2[17, 0] == pytest.approx(7.0, abs=1e-5)
    assert v1[17, 0] == pytest.approx((sum(range(1, 16)) + sum(range(0, 15))) / 30, abs=1e-5)
    # V1's even kernel is anchored at 15: window x-15..x+14 -> interior mean of a ramp is x - 0.5
    assert v1[17, 20] == pytest.approx(19.5, abs=1e-4)
    assert v2[17, 20] == pytest.approx(20.0, abs=1e-4)


@pytest.mark.parametrize("shape", [(1, 6), (6, 1), (2, 2), (3, 3), (7, 9), (8, 8), (31, 23)])
@pytest.mark.parametrize("density", [0.2, 0.5, 0.8])
def test_mode_filter_vectorised_equals_loop(shape, density):
    m = np.random.default_rng(shape[0] * 100 + shape[1]).random(shape) < density
    np.testing.assert_array_equal(L.mode_filter_v1(m), L.mode_filter_v1_reference(m))


def test_mode_filter_edge_quirk_and_ties():
    m = np.zeros((10, 12), dtype=bool)
    m[-1, :] = True  # only the last row: it never votes, so even it turns to 0
    m[:, -1] = True
    assert not L.mode_filter_v1(m).any()
    # 3x3: every window is rows 0:2, cols 0:2 (4 pixels). 2 ones -> tie -> 0; 3 ones -> 1 everywhere
    t = np.zeros((3, 3), dtype=bool)
    t[0, 0] = t[1, 1] = True
    assert not L.mode_filter_v1(t).any()
    t[0, 1] = True
    assert L.mode_filter_v1(t).all()


def test_mean_filter_v2_counts_only_inside_pixels():
    m = np.zeros((9, 9), dtype=bool)
    m[0, 0:2] = True
    m[1, 0:2] = True  # 4 ones in the corner
    out = L.mean_filter_v2(m)
    # (0,0): window rows 0..3, cols 0..3 -> 4/16 = 0.25 -> 0
    assert not out[0, 0]
    m[:3, :3] = True  # 9 ones; (0,0): 9/16 > 0.5, (1,1): 9/25 < 0.5
    out = L.mean_filter_v2(m)
    assert out[0, 0] and not out[1, 1] and not out[4, 4]
    ref = np.zeros_like(m)
    for y in range(9):
        for x in range(9):
            ref[y, x] = m[max(0, y - 3):y + 4, max(0, x - 3):x + 4].mean() > 0.5
    np.testing.assert_array_equal(out, ref)


def test_normalisation_keeps_top_30_percent():
    s = np.array([[0.0, 0.5, 0.7, 0.71, 1.0]], dtype=np.float32)
    n = L.normalized_relevancy(s)
    np.testing.assert_allclose(n, [[0, 0, 0.4, 0.42, 1.0]], atol=1e-6)
    assert ((n > 0.4) == np.array([[False, False, False, True, True]])).all()
    # invariant to affine rescaling of the map
    np.testing.assert_allclose(L.normalized_relevancy(3 * s + 2), n, atol=1e-6)


# ---------------------------------------------------------------------------------------------- IoU

def _sq(h: int, w: int, y: int, x: int, size: int) -> np.ndarray:
    m = np.zeros((h, w), dtype=bool)
    m[y:y + size, x:x + size] = True
    return m


def test_mask_iou_shifted_squares():
    a = _sq(30, 30, 5, 5, 10)
    assert L.mask_iou(a, a) == 1.0
    assert L.mask_iou(a, _sq(30, 30, 5, 10, 10)) == pytest.approx(50 / 150)   # shift 5 in x
    assert L.mask_iou(a, _sq(30, 30, 10, 10, 10)) == pytest.approx(25 / 175)  # shift (5, 5)
    assert L.mask_iou(a, _sq(30, 30, 15, 15, 10)) == 0.0                       # touching corners only
    assert L.mask_iou(np.zeros((4, 4)), np.zeros((4, 4))) == 0.0


def _half_plane(h: int, w: int, c0: int) -> np.ndarray:
    m = np.zeros((h, w), dtype=bool)
    m[:, c0:] = True
    return m


def _gt(mask: np.ndarray, boxes=((0, 0, 1, 1),), cat: str = "thing") -> CategoryGT:
    return CategoryGT(cat, mask, np.asarray(boxes, dtype=np.float64).reshape(-1, 4))


@pytest.mark.parametrize("protocol", L.PROTOCOLS)
def test_perfect_map_gives_iou_one(protocol):
    gt = _half_plane(40, 80, 40)
    res = L.evaluate_query_2d(gt.astype(np.float32)[None], _gt(gt), protocol)
    assert res.iou == 1.0 and res.level == 0
    np.testing.assert_array_equal(res.pred_mask, gt)


@pytest.mark.parametrize("protocol", L.PROTOCOLS)
@pytest.mark.parametrize("shift, expected", [(10, 30 / 40), (-10, 40 / 50), (20, 20 / 40)])
def test_shifted_gt_gives_hand_computed_iou(protocol, shift, expected):
    # the prediction is exactly columns >= 40 (see test_perfect_map); GT starts `shift` columns later
    rel = _half_plane(40, 80, 40).astype(np.float32)[None]
    res = L.evaluate_query_2d(rel, _gt(_half_plane(40, 80, 40 + shift)), protocol)
    assert res.iou == pytest.approx(expected, abs=1e-7)


def test_level_is_chosen_by_max_smoothed_relevancy_not_by_iou():
    gt = _half_plane(40, 80, 40)
    perfect = gt.astype(np.float32)
    shifted = _half_plane(40, 80, 50).astype(np.float32)
    rel = np.stack([0.5 * perfect, shifted, 0.9 * perfect])  # maxima 0.5, 1.0, 0.9
    res = L.evaluate_query_2d(rel, _gt(gt))
    assert res.level == 1
    assert res.ious[0] == 1.0 and res.ious[2] == 1.0
    assert res.iou == pytest.approx(30 / 40)
    assert res.level_scores[1] == pytest.approx(1.0, abs=1e-5)


# ---------------------------------------------------------------------------------------------- localization

def test_localization_ties_keep_every_maximum():
    f = np.zeros((20, 20), dtype=np.float32)
    f[3, 2] = f[12, 10] = 1.0  # two equal maxima at (x=2, y=3) and (x=10, y=12)
    c = L.localization_candidates(f)
    np.testing.assert_array_equal(c, [[2, 3], [10, 12]])
    assert L.candidates_hit(c, np.array([[9, 11, 11, 13]]))            # only the second maximum is inside
    assert not L.candidates_hit(c, np.array([[0, 0, 1, 1]]))
    assert L.candidates_hit(c, np.array([[2, 3, 5, 5]]))               # on the box edge counts
    assert L.candidates_hit(c, np.array([[11, 13, 9, 11]]))            # corner order does not matter
    assert L.candidates_hit(c, np.array([[0, 0, 1, 1], [10, 12, 10, 12]]))  # any of several boxes
    assert not L.candidates_hit(c[:1], np.array([[9, 11, 11, 13]]))


def test_localization_tie_end_to_end():
    # V2's avg-pool of a 0/1 map is exact, so two identical blobs tie bit for bit; the GT box holds only the
    # second (later in row-major order): a first-argmax implementation would miss.
    # Blobs sit >= 24 px from the borders so no clipped (smaller, hence higher-mean) window can hold them.
    r = np.zeros((100, 160), dtype=np.float32)
    r[30:35, 30:35] = 1.0    # candidates: x, y in [20, 44]
    r[60:65, 120:125] = 1.0  # candidates: x in [110, 134], y in [50, 74]
    empty = np.zeros((100, 160), bool)
    res = L.evaluate_query_2d(r[None], _gt(empty, [(105, 45, 140, 80)]), "langsplatv2")
    assert len(res.loc_points) == 2 * 25 * 25 and res.hit
    assert L.evaluate_query_2d(r[None], _gt(empty, [(15, 15, 50, 50)]), "langsplatv2").hit
    assert not L.evaluate_query_2d(r[None], _gt(empty, [(60, 0, 100, 99)]), "langsplatv2").hit


@pytest.mark.parametrize("protocol", L.PROTOCOLS)
def test_localization_uses_unmixed_box_filter_and_picks_level(protocol):
    h, w = 60, 80
    blob = np.zeros((h, w), dtype=np.float32)
    blob[20:30, 50:60] = 1.0
    other = np.zeros((h, w), dtype=np.float32)
    other[25:35, 20:30] = 1.0  # far enough from the borders that no border rule inflates its score
    rel = np.stack([0.5 * blob, blob, 0.8 * other])
    hit_box = [(45, 15, 65, 35)]  # every window fully covering the blob is centred in here
    res = L.evaluate_query_2d(rel, _gt(np.zeros((h, w), bool), hit_box), protocol)
    assert res.loc_level == 1 and res.hit
    assert res.loc_scores[1] == pytest.approx(100 / (900 if protocol == "langsplat" else 841), abs=1e-6)
    res = L.evaluate_query_2d(rel, _gt(np.zeros((h, w), bool), [(0, 0, 20, 20)]), protocol)
    assert not res.hit


# ---------------------------------------------------------------------------------------------- the peers, replayed

def _peer_v1(valid_map: np.ndarray, mask_gt: np.ndarray, boxes: np.ndarray, thresh: float = 0.4):
    """LangSplat eval/evaluate_iou_loc.py activate_stream + lerf_localization for one prompt, verbatim logic."""
    vm = torch.from_numpy(valid_map.copy())
    n_head = vm.shape[0]
    iou_lvl = np.zeros(n_head)
    for i in range(n_head):
        kernel = np.ones((30, 30)) / (30 ** 2)
        avg_filtered = torch.from_numpy(cv2.filter2D(vm[i].numpy(), -1, kernel))
        vm[i] = 0.5 * (avg_filtered + vm[i])
        output = vm[i]
        output = output - torch.min(output)
        output = output / (torch.max(output) + 1e-9)
        output = output * (1.0 - (-1.0)) + (-1.0)
        output = torch.clip(output, 0, 1)
        mask_pred = (output.numpy() > thresh).astype(np.uint8)
        mask_pred = L.mode_filter_v1_reference(mask_pred).astype(np.uint8)
        inter = np.sum(np.logical_and(mask_gt, mask_pred))
        union = np.sum(np.logical_or(mask_gt, mask_pred))
        iou_lvl[i] = inter / union
    score_lvl = torch.zeros((n_head,))
    for i in range(n_head):
        score_lvl[i] = vm[i].max()
    chosen = int(torch.argmax(score_lvl))
    avg = cv2.filter2D(valid_map.transpose(1, 2, 0), -1, np.ones((30, 30)) / 900)
    scores, coords = np.zeros((n_head,)), []
    for i in range(n_head):
        score = avg[..., i].max()
        scores[i] = score
        coords.append(np.asarray(np.nonzero(avg[..., i] == score)).transpose(1, 0)[..., ::-1])
    coord_final = coords[int(np.argmax(scores))]
    hit = 0
    for box in boxes.reshape(-1, 4):
        x1, y1, x2, y2 = box
        x_min, x_max, y_min, y_max = min(x1, x2), max(x1, x2), min(y1, y2), max(y1, y2)
        if any(x_min <= c[0] <= x_max and y_min <= c[1] <= y_max for c in coord_final):
            hit = 1
            break
    return iou_lvl[chosen], chosen, bool(hit), iou_lvl


def _peer_v2(valid_map: np.ndarray, mask_gt: np.ndarray, boxes: np.ndarray, thresh: float = 0.4):
    """LangSplatV2 eval_lerf.py segmentation_process_cuda + localization_process_cuda for one prompt (on CPU)."""
    vm = torch.from_numpy(valid_map.copy())
    n_head = vm.shape[0]
    pool29 = torch.nn.AvgPool2d(kernel_size=29, stride=1, padding=14, count_include_pad=False)
    pool7 = torch.nn.AvgPool2d(kernel_size=7, stride=1, padding=3, count_include_pad=False)
    gt = torch.from_numpy(mask_gt.astype(np.uint8))
    iou_lvl = torch.zeros(n_head)
    for i in range(n_head):
        vm[i] = 0.5 * (pool29(vm[i].unsqueeze(0).unsqueeze(0)).squeeze(0).squeeze(0) + vm[i])
        output = vm[i]
        output = output - torch.min(output)
        output = output / (torch.max(output) + 1e-9)
        output = output * (1.0 - (-1.0)) + (-1.0)
        output = torch.clip(output, 0, 1)
        mask_pred = (output > thresh).type(torch.uint8)
        mask_pred = (pool7(mask_pred.float().unsqueeze(0).unsqueeze(0)) > 0.5).type(torch.uint8).squeeze(0).squeeze(0)
        iou_lvl[i] = torch.sum(torch.logical_and(gt, mask_pred)) / torch.sum(torch.logical_or(gt, mask_pred))
    score_lvl = torch.stack([vm[i].max() for i in range(n_head)])
    chosen = int(torch.argmax(score_lvl))
    avg = pool29(torch.from_numpy(valid_map).unsqueeze(1)).squeeze(1)
    scores, coords = torch.zeros((n_head,)), []
    for i in range(n_head):
        score = avg[i].max()
        coords.append(torch.nonzero((avg[i] == score).type(torch.uint8)))
        scores[i] = score
    coord_final = coords[int(torch.argmax(scores))]
    hit = False
    for box in boxes.reshape(-1, 4):
        x1, y1, x2, y2 = box
        x_min, x_max, y_min, y_max = min(x1, x2), max(x1, x2), min(y1, y2), max(y1, y2)
        if any(x_min <= c[1] <= x_max and y_min <= c[0] <= y_max for c in coord_final):
            hit = True
            break
    return iou_lvl[chosen].item(), chosen, hit, iou_lvl.numpy()


def _random_case(seed: int, h: int = 80, w: int = 100):
    rng = np.random.default_rng(seed)
    rel = np.stack([cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), s) for s in (2, 4, 6)])
    gt = np.zeros((h, w), dtype=bool)
    y, x = rng.integers(0, h - 15), rng.integers(0, w - 20)
    gt[y:y + 15, x:x + 20] = True
    signal = 0.15 * (seed % 2) * cv2.GaussianBlur(gt.astype(np.float32), (0, 0), 3)  # odd seeds: a real response
    rel = (0.4 + 0.2 * rel + signal[None]).astype(np.float32)       # relevancy-like values around 0.5
    boxes = np.array([[x, y, x + 19, y + 14], [rng.integers(0, w), rng.integers(0, h), 3, 4]], dtype=np.float64)
    return rel, gt, boxes


@pytest.mark.parametrize("seed", range(6))
def test_matches_langsplat_v1_code(seed):
    rel, gt, boxes = _random_case(seed)
    iou, lvl, hit, ious = _peer_v1(rel, gt, boxes)
    res = L.evaluate_query_2d(rel, CategoryGT("q", gt, boxes), "langsplat")
    assert (res.iou, res.level, res.hit) == (iou, lvl, hit)
    assert res.ious == tuple(ious)


@pytest.mark.parametrize("seed", range(6))
def test_matches_langsplat_v2_code(seed):
    rel, gt, boxes = _random_case(seed)
    iou, lvl, hit, ious = _peer_v2(rel, gt, boxes)
    res = L.evaluate_query_2d(rel, CategoryGT("q", gt, boxes), "langsplatv2")
    assert (res.iou, res.level, res.hit) == (iou, lvl, hit)
    np.testing.assert_array_equal(np.asarray(res.ious, dtype=np.float32), ious)


def test_hits_vary_across_random_cases():
    # guard: the replay tests above must exercise both outcomes, or they prove little
    hits = {L.evaluate_query_2d(r, CategoryGT("q", g, b)).hit for r, g, b in map(_random_case, range(6))}
    assert hits == {True, False}


# ---------------------------------------------------------------------------------------------- frames, summary

def _frame(h: int = 40, w: int = 80) -> FrameLabels:
    cats = [CategoryGT("a", _half_plane(h, w, 40), np.array([[60, 0, 79, 39.0]])),
            CategoryGT("b", _half_plane(h, w, 50), np.array([[0, 0, 5, 5.0]]))]
    return FrameLabels("frame_00007.jpg", "frame_00007", w, h, cats, source="label/frame_00007.json")


def test_evaluate_frame_and_summarize():
    fr = _frame()
    one = _half_plane(40, 80, 40).astype(np.float32)
    rel = np.stack([one, one])[:, None].repeat(1, axis=0)          # [L=2, 1, H, W] -> wrong Q
    with pytest.raises(InputError, match=r"label/frame_00007\.json"):
        L.evaluate_frame_2d(rel, fr)
    rel = np.stack([np.stack([one, one]), np.stack([one, one])])   # [L=2, Q=2, H, W]
    res = L.evaluate_frame_2d(rel, fr)
    assert [r.category for r in res] == ["a", "b"] and all(r.frame == "frame_00007" for r in res)
    assert res[0].iou == 1.0 and res[1].iou == pytest.approx(30 / 40)
    assert res[0].hit and not res[1].hit
    s = L.summarize(res)
    assert s.miou == pytest.approx((1.0 + 0.75) / 2) and s.loc_acc == 0.5
    assert (s.n_pairs, s.n_hits, s.level_counts) == (2, 1, (2, 0))
    assert s.as_dict()["n_pairs"] == 2
    with pytest.raises(InputError, match=r"info\.width/height"):
        L.evaluate_frame_2d(np.zeros((2, 2, 40, 81), np.float32), fr)
    with pytest.raises(InputError):
        L.summarize([])


def test_shape_mismatch_and_bad_protocol():
    with pytest.raises(InputError, match="'a'"):
        L.evaluate_query_2d(np.zeros((1, 10, 10), np.float32), _gt(np.zeros((10, 11), bool), cat="a"))
    with pytest.raises(ValueError):
        L.evaluate_query_2d(np.zeros((1, 10, 10), np.float32), CategoryGT("a", np.zeros((10, 10), bool),
                                                                          np.zeros((1, 4))), "lerf")


def test_a_new_protocol_is_one_registry_entry(monkeypatch):
    """A Protocol2D added to PROTOCOLS is used by name everywhere: its box filter smooths and localises, its clean-up
    and IoU dtype score (toy protocol: no filter, no clean-up, so every number is computed by hand here)."""
    calls = []

    def ident(x):
        calls.append(x.shape)
        return np.asarray(x, np.float32)

    toy = L.Protocol2D("toy", ident, lambda x: np.asarray(x, np.float64), lambda m: np.asarray(m, bool), np.float32)
    monkeypatch.setitem(L.PROTOCOLS, "toy", toy)
    r = np.zeros((2, 6, 8), np.float32)
    r[0, 1:3, 1:4] = 0.9          # level 0: a 2x3 blob, peak 0.9
    r[1, 2:5, 4:8] = 0.6          # level 1: a 3x4 blob, peak 0.6
    gt = np.zeros((6, 8), bool)
    gt[1:3, 1:3] = True
    res = L.evaluate_query_2d(r, _gt(gt, [(1, 1, 2, 2)]), "toy", mask_thresh=0.4)
    assert calls  # the entry's filter ran
    assert res.level == 0 and res.level_scores == pytest.approx((0.9, 0.6))  # smoothed = 0.5 (r + r) = r
    np.testing.assert_array_equal(res.pred_mask, r[0] > 0.63)  # clip(2 r / 0.9 - 1) > 0.4 <=> r > 0.63
    assert res.iou == pytest.approx(4 / 6) and res.ious[1] == 0.0
    assert res.loc_level == 0 and res.hit and len(res.loc_points) == 6
    assert L.box_filter(r[0], "toy").dtype == np.float32
    with pytest.raises(ValueError, match="unknown 2D protocol 'nope'"):
        L.box_filter(r[0], "nope")


def test_segment_levels_is_the_level_rule_of_the_scores():
    """segment_levels (what `ask` answers with) gives the level and masks evaluate_query_2d scores; ties keep the
    first level."""
    rng = np.random.default_rng(3)
    for protocol in L.PROTOCOLS:
        r = rng.random((3, 40, 50)).astype(np.float32)
        level, masks, scores = L.segment_levels(r, protocol, 0.5)
        res = L.evaluate_query_2d(r, _gt(np.zeros((40, 50), bool)), protocol, mask_thresh=0.5)
        assert level == res.level and tuple(scores) == res.level_scores
        np.testing.assert_array_equal(masks[level], res.pred_mask)
        for lv in range(3):
            np.testing.assert_array_equal(masks[lv], L.predict_mask(r[lv], protocol, 0.5)[0])
    same = np.stack([r[0]] * 2)
    assert L.segment_levels(same)[0] == 0


def test_unmatched_query_scores_an_empty_answer():
    """matched=False (the no-match rule fired): empty mask, IoU 0, no localization hit, whatever the map says."""
    from pipeline.metrics.lerf2d import evaluate_query_2d
    from pipeline.scene.labels import CategoryGT

    r = np.full((2, 80, 90), 0.3, np.float32)
    r[:, 20:60, 25:65] = 0.9
    gt = np.zeros((80, 90), bool)
    gt[20:60, 25:65] = True
    c = CategoryGT("cup", gt, np.array([[25.0, 20.0, 64.0, 59.0]]))
    hit = evaluate_query_2d(r, c)
    assert hit.iou > 0.5 and hit.hit
    miss = evaluate_query_2d(r, c, matched=False)
    assert miss.iou == 0.0 and not miss.hit and not miss.pred_mask.any() and len(miss.loc_points) == 0
