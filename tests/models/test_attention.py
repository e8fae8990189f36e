from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pipeline.models.attention import (CodebookAttention, DecoderState, FoldedAttention, MLPDecoder,
                                       attention_entropy, random_codebook)




def _module(seed: int = 0, d: int = 16, D: int = 64, n_codes: int = 12) -> CodebookAttention:
    init = random_codebook(n_codes, D, seed + 100) * 0.7  # non-unit rows, as k-means centroids are
    return CodebookAttention(d, D, n_codes, d_h=32, codebook_init=init, seed=seed)


def test_forward_is_the_paper_formula():
    mod = _module()
    m = torch.randn(5, 7, 16, generator=torch.Generator().manual_seed(0))
    lhat, a = mod(m)
    assert lhat.shape == (5, 7, 64) and a.shape == (5, 7, 12)
    # written out: softmax(Q(m) K(S)^T / sqrt(d_h)) @ (S / |S|)
    q = m @ mod.q.weight.T + mod.q.bias
    k = mod.codebook @ mod.k.weight.T + mod.k.bias
    a_ref = torch.softmax(q @ k.T / math.sqrt(32), dim=-1)
    v_ref = mod.codebook / mod.codebook.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(a, a_ref)
    torch.testing.assert_close(lhat, a_ref @ v_ref)
    torch.testing.assert_close(a.sum(-1), torch.ones(5, 7))


def test_init_is_seeded_and_random_codebook_has_unit_rows():
    a, b, c = _module(seed=3), _module(seed=3), _module(seed=4)
    assert torch.equal(a.q.weight, b.q.weight) and torch.equal(a.k.bias, b.k.bias)
    assert not torch.equal(a.q.weight, c.q.weight)
    r = random_codebook(10, 32, seed=1)
    assert r.shape == (10, 32) and r.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0, atol=1e-6)
    assert np.array_equal(r, random_codebook(10, 32, seed=1))
    assert not np.allclose(r, random_codebook(10, 32, seed=2))
    # no init -> the random codebook of that seed
    mod = CodebookAttention(4, 32, 10, d_h=8, codebook_init=None, seed=1)
    assert np.array_equal(mod.codebook.detach().numpy(), r)
    with pytest.raises(ValueError):
        CodebookAttention(4, 32, 10, codebook_init=np.zeros((9, 32), np.float32))


def test_entropy():
    n = 8
    uniform = torch.full((4, n), 1.0 / n)
    assert float(attention_entropy(uniform)) == pytest.approx(math.log(n), rel=1e-6)
    onehot = F.one_hot(torch.arange(4) % n, n).float()
    ent = attention_entropy(onehot)
    assert torch.isfinite(ent) and float(ent) == pytest.approx(0.0, abs=1e-9)
    # mean over queries, not sum
    mixed = torch.cat([uniform[:1], onehot[:1]])
    assert float(attention_entropy(mixed)) == pytest.approx(math.log(n) / 2, rel=1e-6)
    # gradient is finite at exact zeros
    a = onehot.clone().requires_grad_(True)
    attention_entropy(a).backward()
    assert torch.isfinite(a.grad).all()


def test_folded_attention_equals_direct_path():
    mod = _module(seed=1)
    m = torch.randn(300, 16, generator=torch.Generator().manual_seed(1)) * 2
    fa = FoldedAttention(mod)
    assert fa.dtype == torch.float32
    with torch.no_grad():
        lhat, a = mod(m)
    torch.testing.assert_close(fa.weights(m), a, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(fa.features(m, normalize=False), lhat, atol=1e-6, rtol=1e-5)
    text = F.normalize(torch.randn(5, 64, generator=torch.Generator().manual_seed(2)), dim=-1)
    s_fast = fa.scores(m, fa.text_table(text))                                     # A (V t) / sqrt(A G A^T)
    s_ref = F.normalize(lhat, dim=-1) @ text.T
    torch.testing.assert_close(s_fast, s_ref, atol=1e-5, rtol=1e-5)
    s_raw = fa.scores(m, fa.text_table(text), normalize=False)
    torch.testing.assert_close(s_raw, lhat @ text.T, atol=1e-5, rtol=1e-5)


def test_mlp_decoder_signature():
    mlp = MLPDecoder(16, 64, hidden=32, seed=0)
    out, a = mlp(torch.zeros(3, 2, 16))
    assert out.shape == (3, 2, 64) and a is None
    assert sum(1 for _ in mlp.modules() if isinstance(_, torch.nn.Linear)) == 3


@pytest.mark.parametrize("kind", ["attention", "mlp"])
def test_decoder_state_round_trip(kind):
    mod = _module(seed=2) if kind == "attention" else MLPDecoder(16, 64, hidden=32, seed=2)
    st = DecoderState.from_module(mod)
    assert st.kind == kind and all(v.dtype == np.float32 for v in st.arrays.values())
    back = st.to_module()
    m = torch.randn(10, 16)
    with torch.no_grad():
        assert torch.equal(mod(m)[0], back(m)[0])
    if kind == "attention":
        assert st.arrays["codebook"].shape == (12, 64)


@pytest.mark.gpu
def test_folded_fp16_on_cuda_matches_fp32():
    mod = _module(seed=3).cuda()
    m = torch.randn(100_000, 16, device="cuda")
    fa = FoldedAttention(mod)
    assert fa.dtype == torch.float16
    text = F.normalize(torch.randn(6, 64, device="cuda"), dim=-1)
    with torch.no_grad():
        ref = F.normalize(mod(m)[0], dim=-1) @ text.T
    s = fa.scores(m, fa.text_table(text)).float()
    assert (s - ref).abs().max() < 5e-3


def test_nearest_centroid_init_is_the_gaussian_assignment():
    """At init, A(m) = softmax_j(-|m - c_j|^2 / (2 sigma2)) for the given LD centres (stage 2's starting point)."""
    from pipeline.models.attention import CodebookAttention, random_codebook

    g = torch.Generator().manual_seed(0)
    d, D, nc = 16, 64, 7
    mod = CodebookAttention(d, D, nc, d_h=32, codebook_init=random_codebook(nc, D, 3), seed=0)
    centers = torch.randn(nc, d, generator=g)
    mod.init_nearest_centroid(centers, sigma2=0.05)
    m = centers[torch.randint(0, nc, (50,), generator=g)] + 0.2 * torch.randn(50, d, generator=g)
    ref = torch.softmax(-((m[:, None] - centers[None]) ** 2).sum(-1) / (2 * 0.05), dim=-1)
    with torch.no_grad():
        got = mod.attention(m)
    assert float((got - ref).abs().max()) < 2e-2  # the remaining rows keep 1% of their random init
    assert torch.equal(got.argmax(1), ((m[:, None] - centers[None]) ** 2).sum(-1).argmin(1))


class _Linear(torch.nn.Module):
    """A decoder the registry does not ship: one Linear layer d -> D (what a new DECODERS entry provides)."""

    kind = "linear"

    def __init__(self, d: int, D: int, seed: int = 0):
        super().__init__()
        self.d, self.D = d, D
        self.lin = torch.nn.Linear(d, D)

    def forward(self, m):
        return self.lin(m), None

    @classmethod
    def for_stage2(cls, cfg, d, D, codebook, seed):
        return cls(d, D, seed)

    def param_groups(self, cfg):
        return [{"params": list(self.parameters()), "lr": cfg.lr}]

    def shape(self):
        return {}

    @classmethod
    def from_state(cls, st):
        return cls(st.d, st.D)


def test_decoder_state_fields_are_the_stored_attrs():
    """meta() is stage2.zarr's attrs["decoders"][level], key for key and in order (stored bytes); from_meta reads
    it back (keys it does not know are ignored)."""
    from pipeline.models.attention import DECODERS

    assert list(DECODERS) == ["attention", "mlp"]
    att = DecoderState.from_module(_module(seed=2))
    assert list(att.meta().items()) == [("kind", "attention"), ("d", 16), ("D", 64), ("n_codes", 12), ("d_h", 32),
                                        ("hidden", 0)]
    mlp = DecoderState.from_module(MLPDecoder(16, 64, hidden=32))
    assert mlp.meta() == {"kind": "mlp", "d": 16, "D": 64, "n_codes": 0, "d_h": 0, "hidden": 32}
    for st in (att, mlp):
        back = DecoderState.from_meta({**st.meta(), "future": 1}, st.arrays)
        assert back.meta() == st.meta() and back.arrays is st.arrays


def test_a_new_decoder_is_one_registry_entry(monkeypatch):
    from pipeline.models.attention import DECODERS

    monkeypatch.setitem(DECODERS, "linear", _Linear)
    orig = _Linear(16, 64)
    st = DecoderState.from_module(orig)
    assert st.meta() == {"kind": "linear", "d": 16, "D": 64, "n_codes": 0, "d_h": 0, "hidden": 0}
    back = st.to_module()
    m = torch.randn(4, 16)
    with torch.no_grad():
        assert isinstance(back, _Linear) and torch.equal(back(m)[0], orig(m)[0])
    monkeypatch.delitem(DECODERS, "linear")
    with pytest.raises(ValueError, match="unknown decoder kind 'linear'"):
        st.to_module()
