from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from pipeline.core.errors import ParamError
from pipeline.models.attention import CodebookAttention, MLPDecoder, random_codebook
from pipeline.query.relevancy import relevancy, relevancy_reference
from pipeline.query.scores import (
    Selection3DConfig,
    classify_gaussians,
    commutation_check,
    gaussian_relevancy,
    knn_indices,
    language_features,
    relevancy_from_scores,
    relevancy_maps,
    render_selection_mask,
    select_gaussians,
    smooth_knn,
    text_scores,
)


def _module(seed: int, d: int = 8, D: int = 32, n_codes: int = 10) -> CodebookAttention:
    return CodebookAttention(d, D, n_codes, d_h=16, codebook_init=random_codebook(n_codes, D, seed + 50) * 0.8,
                             seed=seed)


def _peaked(codes: torch.Tensor, scale: float) -> CodebookAttention:
    """Attention whose logits are scale * m / sqrt(K) over K codes (d = d_h = K): m = e_k picks code k."""
    K, D = codes.shape
    mod = CodebookAttention(K, D, K, d_h=K, codebook_init=codes.numpy())
    with torch.no_grad():
        mod.q.weight.copy_(scale * torch.eye(K))
        mod.q.bias.zero_()
        mod.k.weight.copy_(torch.linalg.pinv(codes).T)                          # K(S) = S pinv(S) = I
        mod.k.bias.zero_()
    return mod


def _texts(n: int, D: int = 32, seed: int = 0) -> torch.Tensor:
    return F.normalize(torch.randn(n, D, generator=torch.Generator().manual_seed(seed)), dim=-1)


def test_fast_and_direct_paths_agree():
    mod = _module(0)
    ld = torch.randn(6, 7, 8, generator=torch.Generator().manual_seed(1))
    f_fast, f_ref = language_features(ld, mod), language_features(ld, mod, fast=False)
    assert f_fast.shape == (6, 7, 32)
    torch.testing.assert_close(f_fast, f_ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(f_ref.norm(dim=-1), torch.ones(6, 7))
    t = _texts(5)
    torch.testing.assert_close(text_scores(ld, mod, t), text_scores(ld, mod, t, fast=False), atol=1e-5, rtol=1e-5)
    pos, neg = t[:3], t[3:]
    s = f_ref @ t.T
    torch.testing.assert_close(relevancy_from_scores(s[..., :3], s[..., 3:]), relevancy(f_ref, pos, neg))


def test_relevancy_maps_equal_a_direct_loop():
    mods = [_module(1), MLPDecoder(8, 32, hidden=16, seed=2), _module(3)]   # the mlp level takes the direct path
    ld = torch.randn(3, 3, 4, 8, generator=torch.Generator().manual_seed(4))
    pos, neg = _texts(2, seed=5), _texts(4, seed=6)
    out = relevancy_maps(ld, mods, pos, neg)
    assert out.shape == (3, 2, 3, 4) and out.dtype == torch.float32
    ref = torch.empty(3, 2, 3, 4, dtype=torch.float64)
    with torch.no_grad():
        for lv in range(3):
            for y in range(3):
                for x in range(4):
                    f = F.normalize(mods[lv](ld[lv, y, x][None])[0], dim=-1)         # [1, D]
                    ref[lv, :, y, x] = relevancy_reference(f, pos, neg)[0]
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(relevancy_maps(ld, mods, pos, neg, fast=False), out, atol=1e-5, rtol=0)
    # 3D is the same computation over Gaussians
    g = gaussian_relevancy(ld.reshape(3, 12, 8), mods, pos, neg)
    torch.testing.assert_close(g, out.permute(0, 2, 3, 1).reshape(3, 12, 2))


def test_a_new_relevancy_formula_is_one_registry_entry(monkeypatch):
    """A formula added to RELEVANCY reaches 2D maps and 3D relevancy on both paths (the fast one hands it the text
    scores) and the perfect-feature ceiling, by name (toy formula: the plain cosine with each positive)."""
    from pipeline.query import relevancy as R
    from pipeline.query.ceiling import perfect_relevancy

    monkeypatch.setitem(R.RELEVANCY, "cosine", lambda f, pos, neg, t, chunk: f.float() @ pos.float().T)
    mods = [_module(1), MLPDecoder(8, 32, hidden=16, seed=2)]   # fast path, direct path
    ld = torch.randn(2, 3, 4, 8, generator=torch.Generator().manual_seed(4))
    pos, neg = _texts(2, seed=5), _texts(4, seed=6)
    ref = torch.stack([(language_features(ld[i], m, fast=False) @ pos.T).permute(2, 0, 1)
                       for i, m in enumerate(mods)])                                   # [L, Q, H, W]
    out = relevancy_maps(ld, mods, pos, neg, formula="cosine")
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=0)
    assert not torch.allclose(out, relevancy_maps(ld, mods, pos, neg), atol=0.05)  # not LERF's numbers
    g = gaussian_relevancy(ld.reshape(2, 12, 8), mods, pos, neg, formula="cosine")
    torch.testing.assert_close(g, out.permute(0, 2, 3, 1).reshape(2, 12, 2))

    class Text:
        def encode_image_names(self, names):
            return F.normalize(torch.ones(len(names), 32), dim=-1).numpy()

    c = perfect_relevancy(torch.zeros(3, 4, dtype=torch.int64).numpy(), {}, Text(), pos, neg, 10.0, "cosine")
    torch.testing.assert_close(c, (F.normalize(torch.ones(1, 32), dim=-1) @ pos.T)[0][:, None, None].expand(2, 3, 4))
    with pytest.raises(ValueError, match="unknown relevancy formula 'nope'"):
        relevancy(ld[0], pos, neg, formula="nope")


def _rel() -> torch.Tensor:
    """[L=2, N=6, Q=3]: q0 best on level 0 (Gaussians 0, 1), q1 matches nothing (all < 0.5; its max 0.45 is on
    level 0), q2 best on level 1 (Gaussians 3, 4)."""
    r = torch.full((2, 6, 3), 0.2)
    r[0, :, 0] = torch.tensor([0.90, 0.85, 0.20, 0.10, 0.30, 0.40])
    r[1, :, 0] = torch.tensor([0.60, 0.55, 0.50, 0.40, 0.30, 0.20])
    r[0, :, 1] = torch.tensor([0.30, 0.45, 0.10, 0.10, 0.20, 0.15])
    r[1, :, 1] = torch.tensor([0.20, 0.25, 0.10, 0.40, 0.10, 0.10])
    r[0, :, 2] = torch.tensor([0.10, 0.10, 0.30, 0.70, 0.60, 0.10])
    r[1, :, 2] = torch.tensor([0.10, 0.10, 0.10, 0.95, 0.90, 0.10])
    return r


def test_selection_rule_on_handcrafted_relevancy():
    cfg = Selection3DConfig(min_support=None, gap=0.15, smooth_k=0)  # no_match 0.5
    sel = select_gaussians(_rel(), cfg)
    assert sel.level.tolist() == [0, 0, 1]
    assert sel.selected[0].nonzero().squeeze(1).tolist() == [0, 1]       # within 0.15 of the best (0.90)
    assert not sel.selected[1].any() and sel.matched.tolist() == [True, False, True]  # max 0.45 <= 0.5: no match
    assert sel.selected[2].nonzero().squeeze(1).tolist() == [3, 4]
    torch.testing.assert_close(sel.max_relevancy, torch.tensor([0.90, 0.45, 0.95]))
    # VALA's min-max rule: a higher tau keeps only the top one; the unmatched query still selects nothing
    mm = select_gaussians(_rel(), Selection3DConfig(rule="minmax", tau=0.9, min_support=None, smooth_k=0))
    assert mm.selected[0].nonzero().squeeze(1).tolist() == [0] and not mm.selected[1].any()
    # candidates: support (which Gaussians semantic supervision reached) and opacity filters
    sup = torch.tensor([5.0, 0.0, 5.0, 5.0, 5.0, 5.0])
    assert select_gaussians(_rel(), Selection3DConfig(gap=0.15, smooth_k=0), support=sup).selected[0].nonzero().squeeze(1).tolist() == [0]
    opac = torch.tensor([0.9, 0.05, 0.9, 0.9, 0.9, 0.9])
    op = select_gaussians(_rel(), Selection3DConfig(min_support=None, min_opacity=0.1, smooth_k=0), opacities=opac)
    assert op.selected[0].nonzero().squeeze(1).tolist() == [0]
    with pytest.raises(ValueError, match="support"):
        select_gaussians(_rel(), Selection3DConfig(smooth_k=0))
    with pytest.raises(ValueError, match="neighbour"):
        select_gaussians(_rel(), Selection3DConfig(min_support=None))
    fixed = select_gaussians(_rel(), Selection3DConfig(level=1, min_support=None, gap=0.15, smooth_k=0))
    assert fixed.level.tolist() == [1, 1, 1] and fixed.selected[0].nonzero().squeeze(1).tolist() == [0, 1]
    with pytest.raises(ParamError, match="tau"):
        Selection3DConfig(tau=1.5).validate()
    with pytest.raises(ParamError, match="rule"):
        Selection3DConfig(rule="best").validate()


def test_selection_is_monotonic_in_its_thresholds():
    """A wider gap (or a lower tau, or a lower no-match threshold) never drops a selected Gaussian."""
    g = torch.Generator().manual_seed(0)
    rel = torch.rand(3, 400, 6, generator=g) * 0.6 + 0.2  # [L, N, Q] in [0.2, 0.8]
    sup = torch.rand(400, generator=g)
    nn = knn_indices(torch.rand(400, 3, generator=g), 10)

    def sel(**kw):
        return select_gaussians(rel, Selection3DConfig(**kw), support=sup, neighbors=nn).selected

    prev = sel(gap=0.01)
    for gap in (0.05, 0.1, 0.2, 0.4, 0.9):
        cur = sel(gap=gap)
        assert bool((prev <= cur).all()) and int(cur.sum()) >= int(prev.sum())
        prev = cur
    assert int(prev.sum()) > int(sel(gap=0.01).sum())  # the sweep did widen the selection
    prev = sel(rule="minmax", tau=0.95)
    for tau in (0.8, 0.6, 0.3, 0.0):
        cur = sel(rule="minmax", tau=tau)
        assert bool((prev <= cur).all())
        prev = cur
    prev = sel(no_match=0.79)
    for nm in (0.7, 0.6, 0.5, 0.3):
        cur = sel(no_match=nm)
        assert bool((prev <= cur).all())
        prev = cur


def test_knn_smoothing_equals_a_direct_gather():
    g = torch.Generator().manual_seed(3)
    means = torch.rand(300, 3, generator=g)
    nn = knn_indices(means, 10)  # [N, 10]
    d = torch.cdist(means, means)
    assert torch.equal(nn[:, 0], torch.arange(300))  # itself first
    kth = d.sort(dim=1).values[:, 9]
    assert bool((d.gather(1, nn).amax(1) <= kth + 1e-6).all())  # the 10 nearest
    rel = torch.rand(2, 300, 4, generator=g)
    ref = 0.5 * (rel + rel[:, nn, :].mean(2))  # [L, N, k, Q] -> mean over k
    torch.testing.assert_close(smooth_knn(rel, nn), ref)


def _cam(W: int = 40, H: int = 30, f: float = 40.0) -> tuple[torch.Tensor, torch.Tensor]:
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=torch.float32)
    return torch.eye(4), K


def test_render_selection_mask_renders_only_selected():
    W, H = 40, 30
    vm, K = _cam(W, H)
    means = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 4.0]])                # A in front, B behind and larger
    quats = torch.tensor([[1.0, 0, 0, 0]] * 2)
    scales = torch.tensor([[0.3] * 3, [1.2] * 3])
    opac = torch.tensor([0.99, 0.99])
    a_only = render_selection_mask(means, quats, scales, opac, torch.tensor([True, False]), vm, K, W, H)
    b_only = render_selection_mask(means, quats, scales, opac, torch.tensor([False, True]), vm, K, W, H)
    none = render_selection_mask(means, quats, scales, opac, torch.tensor([False, False]), vm, K, W, H)
    assert a_only.dtype == torch.bool and a_only.shape == (H, W) and not none.any()
    # A's footprint: alpha = 0.99 exp(-r^2 / (2 sigma^2)) > 0.7, sigma^2 = (f s / z)^2 + eps2d
    r = math.sqrt(((40 * 0.3 / 2.0) ** 2 + 0.3) * 2 * math.log(0.99 / 0.7))
    n = int(a_only.sum())
    assert abs(n - math.pi * r * r) < 0.15 * math.pi * r * r
    assert a_only[H // 2, W // 2] and not a_only[0, 0]
    assert b_only.sum() > 3 * n and b_only[H // 2, W // 2]                 # A is not rendered, so no occlusion
    assert not b_only[0, 0]


def test_point_argmax_classes():
    codes = _texts(4)
    mod = _peaked(codes, scale=20.0)
    m = F.one_hot(torch.tensor([2, 0, 3, 3, 1]), 4).float()
    assert classify_gaussians(m, mod, codes).tolist() == [2, 0, 3, 3, 1]
    assert classify_gaussians(m, mod, codes[[3, 2, 1, 0]]).tolist() == [1, 3, 0, 0, 2]
    rnd = _module(7)
    mm = torch.randn(50, 8, generator=torch.Generator().manual_seed(8))
    t = _texts(6, seed=9)
    got = classify_gaussians(mm, rnd, t)
    assert got.dtype == torch.int64
    assert torch.equal(got, classify_gaussians(mm, rnd, t, fast=False))


def _blobs(n: int, seed: int, spread: float, scale: float):
    g = torch.Generator().manual_seed(seed)
    means = torch.cat([(torch.rand(n, 2, generator=g) - 0.5) * spread, 3 + torch.rand(n, 1, generator=g)], 1)
    quats = F.normalize(torch.randn(n, 4, generator=g), dim=-1)
    scales = scale * (0.5 + torch.rand(n, 3, generator=g))
    opac = 0.5 + 0.5 * torch.rand(n, generator=g)
    return means, quats, scales, opac


def test_commutation_check():
    W, H = 40, 30
    vm, K = _cam(W, H)
    # linear case: attention independent of m (Q = 0) -> L_hat constant -> both maps proportional -> cos 1
    means, quats, scales, opac = _blobs(30, 0, 2.0, 0.15)
    lin = _module(1, d=8)
    with torch.no_grad():
        lin.q.weight.zero_()
    m = torch.randn(30, 8, generator=torch.Generator().manual_seed(2))
    c_lin = commutation_check(means, quats, scales, opac, m, lin, vm, K, W, H, channel_chunk=8)
    assert c_lin == pytest.approx(1.0, abs=1e-5)
    # one-hot case: two separated objects, each Gaussian's m = 10 e_k of its object, peaked attention
    codes = _texts(2)
    peaked = _peaked(codes, scale=10.0)
    ma, qa, sa, oa = _blobs(20, 3, 0.6, 0.1)
    mb, qb, sb, ob = _blobs(20, 4, 0.6, 0.1)
    ma[:, 0] -= 0.8
    mb[:, 0] += 0.8
    means2, quats2 = torch.cat([ma, mb]), torch.cat([qa, qb])
    scales2, opac2 = torch.cat([sa, sb]), torch.cat([oa, ob])
    m2 = 10.0 * F.one_hot(torch.tensor([0] * 20 + [1] * 20), 2).float()
    c_hot = commutation_check(means2, quats2, scales2, opac2, m2, peaked, vm, K, W, H)
    assert c_hot > 0.999
    # general case: overlapping Gaussians with different m. Near-uniform attention (fresh init) is almost linear;
    # sharp attention (Q x 20) is not, and the check shows it
    c_soft = commutation_check(means, quats, scales, opac, 3 * m, _module(5, d=8), vm, K, W, H, channel_chunk=8)
    sharp = _module(5, d=8)
    with torch.no_grad():
        sharp.q.weight.mul_(20.0)
    c_sharp = commutation_check(means, quats, scales, opac, 3 * m, sharp, vm, K, W, H, channel_chunk=8)
    print(f"commutation mean cos: linear {c_lin:.6f}, one-hot {c_hot:.6f}, random soft attention {c_soft:.4f}, "
          f"random sharp attention {c_sharp:.4f}")
    assert c_soft > 0.99 and 0.5 < c_sharp < 0.99


# ------------------------------------------------------------------------------------------ GPU speed
def _gpu_scene(n: int, W: int, H: int):
    g = torch.Generator(device="cuda").manual_seed(0)
    f = 0.9 * W
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], device="cuda")
    z = 2 + 3 * torch.rand(n, 1, device="cuda", generator=g)
    xy = (torch.rand(n, 2, device="cuda", generator=g) - 0.5) * z * torch.tensor([W / f, H / f], device="cuda")
    means = torch.cat([xy, z], 1)
    quats = F.normalize(torch.randn(n, 4, device="cuda", generator=g), dim=-1)
    scales = 0.005 + 0.01 * torch.rand(n, 3, device="cuda", generator=g)
    opac = torch.rand(n, device="cuda", generator=g)
    return means, quats, scales, opac, torch.eye(4, device="cuda"), K


@pytest.mark.gpu
def test_fast_relevancy_equals_direct_at_1m_gaussians_on_cuda():
    """The fast 2D relevancy (A . (V t), fp16 folds) against the direct 512-D path on a 1M-Gaussian 988x731 LD
    render, and the 3D selection over 1M x 3 levels runs. Speed lives in bench/query.py, not here."""
    from pipeline.render import rasterize

    W, H, N, d, D, Nc = 988, 731, 1_000_000, 16, 512, 64
    means, quats, scales, opac, vm, K = _gpu_scene(N, W, H)
    m = torch.randn(N, d, device="cuda") * 0.3
    mod = CodebookAttention(d, D, Nc, codebook_init=random_codebook(Nc, D, 0)).cuda().eval()
    pos, neg = F.normalize(torch.randn(5, D, device="cuda"), dim=-1), F.normalize(torch.randn(4, D, device="cuda"),
                                                                                   dim=-1)
    ld = rasterize(means, quats, scales, opac, m, vm[None], K[None], W, H)[0][0]  # [H, W, d]
    assert ld.shape == (H, W, d) and float(ld.abs().max()) > 0
    fast = relevancy_maps(ld[None], [mod], pos, neg)
    ref = relevancy_maps(ld[None], [mod], pos, neg, fast=False)
    assert float((fast - ref).abs().max()) < 2e-2
    sel = select_gaussians(gaussian_relevancy(m[None].expand(3, N, d), [mod] * 3, pos, neg),
                          Selection3DConfig(min_support=None, smooth_k=0))
    assert sel.selected.shape == (5, N) and sel.selected.dtype == torch.bool
