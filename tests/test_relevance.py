"""pipeline.query.relevancy: the fast relevancy equals the LERF formula written out."""

from __future__ import annotations

import math

import pytest
import torch

from pipeline.query.relevancy import NEGATIVES, relevancy, relevancy_reference


def _unit(*shape: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*shape, generator=g)
    return x / x.norm(dim=-1, keepdim=True)


def test_negatives_are_the_canonical_four():
    assert NEGATIVES == ("object", "things", "stuff", "texture")


def test_equals_direct_formula_on_unit_features():
    feats, pos, neg = _unit(3, 5, 7, 32, seed=0), _unit(6, 32, seed=1), _unit(4, 32, seed=2)
    fast = relevancy(feats, pos, neg)
    ref = relevancy_reference(feats, pos, neg)
    assert fast.shape == (3, 5, 7, 6) and fast.dtype == torch.float32
    torch.testing.assert_close(fast.double(), ref, atol=1e-6, rtol=0)


def test_hand_computed_value():
    # s_p = 0.3, s_n = (0.1, 0.2): min_j sigmoid(10 (s_p - s_j)) = sigmoid(1)
    feats = torch.tensor([[1.0, 0.0, 0.0]])
    pos = torch.tensor([[0.3, 1.0, 0.0]])
    neg = torch.tensor([[0.1, 0.0, 1.0], [0.2, 0.0, 1.0]])
    out = relevancy(feats, pos, neg)
    assert out.item() == pytest.approx(1 / (1 + math.exp(-1.0)), abs=1e-7)
    d = torch.float64
    ref = relevancy_reference(feats.to(d), torch.tensor([[0.3, 1.0, 0.0]], dtype=d),
                              torch.tensor([[0.1, 0.0, 1.0], [0.2, 0.0, 1.0]], dtype=d))
    assert ref.item() == pytest.approx(1 / (1 + math.exp(-1.0)), abs=1e-12)


def test_positive_among_negatives_caps_at_one_half():
    f = _unit(10, 8, seed=3)
    t = _unit(1, 8, seed=4)
    out = relevancy(f, t, t)  # the only negative is the positive itself: an exact tie
    torch.testing.assert_close(out, torch.full_like(out, 0.5), atol=1e-7, rtol=0)
    out = relevancy(f, t, torch.cat([t, _unit(3, 8, seed=5)]))  # min over negatives can only go lower
    assert (out <= 0.5 + 1e-7).all() and (out < 0.5 - 1e-3).any()


def test_stable_for_large_non_unit_features():
    # |t*s| up to ~300: exp() overflows float32 in the direct formula, the sigmoid form stays exact.
    feats = _unit(50, 16, seed=6) * 30.0
    pos, neg = _unit(3, 16, seed=7), _unit(4, 16, seed=8)
    direct32 = torch.exp(10 * feats @ pos.T)[..., None] / (
        torch.exp(10 * feats @ pos.T)[..., None] + torch.exp(10 * feats @ neg.T)[:, None, :])
    assert not torch.isfinite(direct32).all()  # the naive float32 formula breaks here
    fast = relevancy(feats, pos, neg)
    assert torch.isfinite(fast).all()
    # float32 rounding of s ~ 30 moves t*s by ~3e-5, hence the looser tolerance
    torch.testing.assert_close(fast.double(), relevancy_reference(feats, pos, neg), atol=1e-5, rtol=0)


def test_chunking_does_not_change_values_and_half_inputs_score_in_fp32():
    feats, pos, neg = _unit(257, 32, seed=9), _unit(5, 32, seed=10), _unit(4, 32, seed=11)
    a = relevancy(feats, pos, neg, chunk_size=1 << 20)
    b = relevancy(feats, pos, neg, chunk_size=7)
    torch.testing.assert_close(a, b, atol=1e-7, rtol=0)
    h = relevancy(feats.half(), pos.half(), neg.half())
    assert h.dtype == torch.float32
    torch.testing.assert_close(h, a, atol=5e-3, rtol=0)


def test_temperature_is_used():
    feats, pos, neg = _unit(20, 8, seed=12), _unit(2, 8, seed=13), _unit(4, 8, seed=14)
    torch.testing.assert_close(relevancy(feats, pos, neg, temperature=3.0).double(),
                               relevancy_reference(feats, pos, neg, temperature=3.0), atol=1e-6, rtol=0)
    assert not torch.allclose(relevancy(feats, pos, neg, 3.0), relevancy(feats, pos, neg, 10.0))


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        relevancy(torch.zeros(4, 8), torch.zeros(2, 7), torch.zeros(4, 8))
    with pytest.raises(ValueError):
        relevancy(torch.zeros(4, 8), torch.zeros(2, 8), torch.zeros(0, 8))
