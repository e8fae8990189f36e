from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.core.errors import InputError, ParamError, TrainingError
from pipeline.core.params import check, from_dict
from pipeline.models.attention import random_codebook
from pipeline.train.stage2 import PixelPoolBuilder, Stage2Config, Stage2Data, Stage2Level, train_stage2


def _synthetic(seed: int = 0, n_codes: int = 8, D: int = 64, d: int = 16, V: int = 4, H: int = 24, W: int = 32,
               rows_per_code: int = 6, noise: float = 0.05):
    """Mask features = known unit code + noise (norm ~noise), renormalised; LD query = linear map of the code
    index + noise (std 0.05). Codebook init = per-code mean of the features (what k-means converges to)."""
    rng = np.random.default_rng(seed)
    codes = rng.standard_normal((n_codes, D))
    codes /= np.linalg.norm(codes, axis=1, keepdims=True)
    code_of_row = np.repeat(np.arange(n_codes), rows_per_code)
    feats = codes[code_of_row] + noise * rng.standard_normal((len(code_of_row), D)) / np.sqrt(D)
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    proj = 0.5 * rng.standard_normal((n_codes, d))
    fi = rng.integers(-1, len(code_of_row), size=(V, H, W)).astype(np.int32)       # -1: no mask
    ld = proj[code_of_row[np.maximum(fi, 0)]] + 0.05 * rng.standard_normal((V, H, W, d))
    ld[fi < 0] = 0.0
    cb = np.stack([feats[code_of_row == k].mean(0) for k in range(n_codes)])
    data = Stage2Data.from_dense(["s"], [ld.astype(np.float32)], [fi], feats.astype(np.float32),
                                 cb.astype(np.float32), pool_per_view=10**6, seed=seed)
    return data, codes, code_of_row


CFG = Stage2Config(iterations=200, n_pixels=512, lr=1e-2, lr_codebook=1e-2, log_every=50, ckpt_every=50)


def test_recovers_target_features():
    data, codes, _ = _synthetic()
    res = train_stage2(data, CFG)
    lv = res.levels[0]
    print(f"synthetic stage2: final mean cos(L, L_hat) = {lv.final_cos:.4f}, entropy = {lv.final_entropy:.4f}")
    assert lv.final_cos >= 0.95
    assert res.work_done == CFG.iterations == lv.work_done
    assert lv.curves.step.tolist() == [50, 100, 150, 200]
    assert lv.curves.cos[-1] > lv.curves.cos[0] - 1e-6 and lv.curves.loss[-1] < lv.curves.loss[0]
    assert lv.usage.shape == (8,) and lv.usage.sum() == min(CFG.usage_pixels, data.levels[0].ld.shape[0])
    assert (lv.usage > 0).sum() == 8          # every code answers its own pixels
    assert lv.state.kind == "attention" and lv.state.arrays["codebook"].shape == (8, 64)


def test_deterministic_on_cpu():
    data, _, _ = _synthetic(seed=1)
    cfg = replace(CFG, iterations=60)
    a, b = train_stage2(data, cfg), train_stage2(data, cfg)
    for k, v in a.levels[0].state.arrays.items():
        assert np.array_equal(v, b.levels[0].state.arrays[k]), k
    assert np.array_equal(a.levels[0].curves.loss, b.levels[0].curves.loss)


def test_entropy_term_lowers_attention_entropy():
    data, _, _ = _synthetic(seed=2)
    cfg = replace(CFG, iterations=300, lr=1e-3, lr_codebook=1e-3)
    low = train_stage2(data, replace(cfg, lambda_entropy=0.0)).levels[0]
    high = train_stage2(data, replace(cfg, lambda_entropy=0.1)).levels[0]
    print(f"entropy: lambda 0 -> {low.final_entropy:.3f}, lambda 0.1 -> {high.final_entropy:.3f}")
    assert high.final_entropy < 0.7 * low.final_entropy


def test_random_init_differs_from_kmeans_init():
    data, _, _ = _synthetic(seed=3)
    cfg = replace(CFG, iterations=1, lr_codebook=1e-9)   # one step, codebook practically frozen
    km = train_stage2(data, cfg).levels[0].state.arrays["codebook"]
    rnd = train_stage2(data, replace(cfg, codebook_init="random")).levels[0].state.arrays["codebook"]
    np.testing.assert_allclose(km, data.codebook, atol=1e-6)
    np.testing.assert_allclose(rnd, random_codebook(8, 64, seed=0), atol=1e-6)   # level 0 seed (train_stage2's)
    assert rnd.shape == km.shape and not np.allclose(rnd, km, atol=0.1)
    # and it trains to a different codebook
    full = replace(CFG, iterations=100)
    a = train_stage2(data, full).levels[0].state.arrays["codebook"]
    b = train_stage2(data, replace(full, codebook_init="random")).levels[0].state.arrays["codebook"]
    assert not np.allclose(a, b, atol=0.1)


def test_mlp_decoder_ablation_trains():
    data, _, _ = _synthetic(seed=4)
    lv = train_stage2(data, replace(CFG, decoder="mlp", iterations=100)).levels[0]
    assert lv.state.kind == "mlp" and "codebook" not in lv.state.arrays
    assert lv.final_entropy == 0.0 and np.all(lv.curves.l_entropy == 0.0)
    assert lv.final_cos > 0.9 and lv.usage.sum() > 0


def test_a_new_decoder_trains_through_its_registry_entry(monkeypatch):
    """Stage 2 builds, optimises and stores a decoder by its DECODERS entry alone (a one-layer linear decoder)."""
    from pipeline.models.attention import DECODERS
    from tests.models.test_attention import _Linear

    monkeypatch.setitem(DECODERS, "linear", _Linear)
    data, _, _ = _synthetic(seed=4)
    lv = train_stage2(data, replace(CFG, decoder="linear", iterations=100)).levels[0]
    assert lv.state.kind == "linear" and sorted(lv.state.arrays) == ["lin.bias", "lin.weight"]
    assert lv.final_entropy == 0.0 and lv.final_cos > 0.5 and lv.curves.cos[-1] > lv.curves.cos[0]
    with pytest.raises(ParamError, match="decoder: expected one of 'attention', 'mlp', 'linear', got 'nope'"):
        check(replace(CFG, decoder="nope"), "stage2")  # the loader's check, as train_stage2 runs it


def test_resume_is_exact(tmp_path, capsys):
    data, _, _ = _synthetic(seed=5)
    cfg = replace(CFG, iterations=100)
    straight = train_stage2(data, cfg).levels[0]
    first = train_stage2(data, replace(cfg, iterations=50), ckpt_dir=tmp_path).levels[0]
    assert first.work_done == 50 and (tmp_path / "stage2_s.pt").exists()
    resumed = train_stage2(data, cfg, ckpt_dir=tmp_path).levels[0]
    assert resumed.work_done == 50
    for k, v in straight.state.arrays.items():
        assert np.array_equal(v, resumed.state.arrays[k]), k
    assert np.array_equal(straight.curves.loss, resumed.curves.loss)
    again = train_stage2(data, cfg, ckpt_dir=tmp_path).levels[0]
    assert again.work_done == 0 and np.array_equal(again.state.arrays["codebook"], straight.state.arrays["codebook"])
    # another seed, or other settings: the checkpoint is not used
    capsys.readouterr()
    seeded = train_stage2(data, cfg, ckpt_dir=tmp_path, seed=1).levels[0]
    assert seeded.work_done == 100 and "other settings or data; starting fresh" in capsys.readouterr().err
    assert not np.array_equal(seeded.state.arrays["codebook"], straight.state.arrays["codebook"])
    other = train_stage2(data, replace(cfg, lambda_entropy=0.01), ckpt_dir=tmp_path).levels[0]
    assert other.work_done == 100
    assert not list(tmp_path.glob("*.tmp"))
    # a broken checkpoint is named and that level starts afresh (issue 20): same result as a straight run
    (tmp_path / "stage2_s.pt").write_bytes(b"not a checkpoint")
    capsys.readouterr()
    fresh = train_stage2(data, cfg, ckpt_dir=tmp_path).levels[0]
    said = capsys.readouterr()
    assert "stage2_s.pt: unreadable checkpoint" in said.err + said.out and "starting fresh" in said.err + said.out
    assert fresh.work_done == 100
    assert np.array_equal(fresh.state.arrays["codebook"], straight.state.arrays["codebook"])


def test_non_finite_loss_names_iteration_and_term():
    data, _, _ = _synthetic(seed=6)
    with pytest.raises(TrainingError, match=r"iteration \d+ \(term: \w+\)"):
        train_stage2(data, replace(CFG, lr=1e30, lr_codebook=1e30, iterations=50))


def test_config_and_data_validation():
    with pytest.raises(ParamError, match="lambda_entropy"):
        Stage2Config(lambda_entropy=-1.0).validate()
    with pytest.raises(ParamError, match="ckpt_every"):
        Stage2Config(log_every=30, ckpt_every=100).validate()
    data, _, _ = _synthetic(seed=7)
    # types are the loader's (pipeline.core.params), also for a config built in Python
    with pytest.raises(ParamError, match=r"stage2\.codebook_init: expected one of 'kmeans', 'random'"):
        train_stage2(data, Stage2Config(codebook_init="kmedoids"))  # type: ignore[arg-type]
    with pytest.raises(ParamError, match=r"stage2\.cuda_graph: expected true/false"):
        train_stage2(data, Stage2Config(cuda_graph=1))  # type: ignore[arg-type]
    # the seed is base.seed (train_stage2's argument): a `stage2.seed` key would do nothing, so it is refused
    with pytest.raises(ParamError, match=r"stage2\.seed: unknown parameter"):
        from_dict(Stage2Config, {"seed": 3}, "stage2")
    lv = data.levels[0]
    bad = Stage2Data((Stage2Level("s", lv.ld, lv.row + 10**6),), data.features, data.codebook)
    with pytest.raises(InputError, match="row out of range"):
        train_stage2(bad, CFG)
    bad_cb = Stage2Data(data.levels, data.features, data.codebook[:, :10])
    with pytest.raises(InputError, match="codebook"):
        train_stage2(bad_cb, CFG)


def test_pixel_pool_only_masked_pixels_and_torch_equals_numpy():
    rng = np.random.default_rng(0)
    fi = rng.integers(-1, 5, size=(2, 10, 12)).astype(np.int32)
    ld = rng.standard_normal((2, 10, 12, 4)).astype(np.float32)
    a, b = PixelPoolBuilder("m", 30, seed=1), PixelPoolBuilder("m", 30, seed=1)
    for v in range(2):
        a.add_view(ld[v], fi[v])
        b.add_view(torch.from_numpy(ld[v]), torch.from_numpy(fi[v]))
    pa, pb = a.finish(), b.finish()
    assert pa.ld.dtype == np.float16 and pa.row.dtype == np.int32 and pa.ld.shape == (60, 4)
    assert np.array_equal(pa.ld, pb.ld) and np.array_equal(pa.row, pb.row)
    assert (pa.row >= 0).all()
    # each pooled pixel is a real (ld, row) pair of its view
    flat_ld, flat_fi = ld[0].reshape(-1, 4).astype(np.float16), fi[0].reshape(-1)
    for x, r in zip(pa.ld[:30], pa.row[:30]):
        hits = np.flatnonzero((flat_ld == x).all(1))
        assert len(hits) and flat_fi[hits[0]] == r
    small = PixelPoolBuilder("m", 10**6, seed=0)
    small.add_view(ld[0], fi[0])
    assert small.finish().ld.shape[0] == int((fi[0] >= 0).sum())
    empty = PixelPoolBuilder("m", 10, seed=0)
    empty.add_view(ld[0], np.full((10, 12), -1, np.int32))
    with pytest.raises(InputError, match="no masked pixel"):
        empty.finish()


@pytest.mark.gpu
def test_cuda_graph_iterations_equal_eager_and_resume(tmp_path):
    """The CUDA-graph replay (cfg.cuda_graph) draws the same pixels and takes the same steps as eager CUDA
    iterations, and a graphed run stopped at a checkpoint resumes to the straight run's result."""
    data, _, _ = _synthetic(seed=2)
    cfg = replace(CFG, iterations=100, ckpt_every=50)
    eager = train_stage2(data, replace(cfg, cuda_graph=False), device="cuda").levels[0]
    graph = train_stage2(data, cfg, device="cuda").levels[0]
    np.testing.assert_allclose(graph.curves.loss, eager.curves.loss, rtol=1e-5, atol=1e-6)
    for k, v in eager.state.arrays.items():
        np.testing.assert_allclose(graph.state.arrays[k], v, rtol=1e-4, atol=1e-5, err_msg=k)
    half = train_stage2(data, replace(cfg, iterations=50), device="cuda", ckpt_dir=tmp_path).levels[0]
    assert half.work_done == 50
    resumed = train_stage2(data, cfg, device="cuda", ckpt_dir=tmp_path).levels[0]
    assert resumed.work_done == 50
    np.testing.assert_allclose(resumed.curves.loss, graph.curves.loss, rtol=1e-5, atol=1e-6)
    for k, v in graph.state.arrays.items():
        np.testing.assert_allclose(resumed.state.arrays[k], v, rtol=1e-4, atol=1e-5, err_msg=k)


@pytest.mark.parametrize("scale", [1.0, 1e-5])
def test_fast_losses_equal_the_reference_with_gradients(scale):
    """_losses_fast (|L_hat| from A G A^T, |L| precomputed) against _losses, values and every parameter's grad;
    scale=1e-5 shrinks the targets to exercise the eps rule's neighbourhood."""
    from pipeline.models.attention import CodebookAttention
    from pipeline.train.stage2 import _losses, _losses_fast

    torch.manual_seed(0)
    mod = CodebookAttention(16, 64, 8, 32, seed=3).double()
    m = torch.randn(300, 16, dtype=torch.float64)
    target = torch.nn.functional.normalize(torch.randn(300, 64, dtype=torch.float64), dim=-1) * scale
    out = {}
    for name, fn in (("ref", lambda: _losses(mod, m, target)),
                     ("fast", lambda: _losses_fast(mod, m, target, target.norm(dim=1)))):
        mod.zero_grad()
        omc, l1, ent, attn = fn()
        (omc + l1 + 0.001 * ent).backward()
        out[name] = ([omc.detach(), l1.detach(), ent.detach(), attn.detach()],
                     {k: p.grad.clone() for k, p in mod.named_parameters()})
    for a, b in zip(out["fast"][0], out["ref"][0]):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    assert out["ref"][1].keys() == out["fast"][1].keys()
    for k, g in out["ref"][1].items():
        assert float(g.abs().max()) > 0, k
        torch.testing.assert_close(out["fast"][1][k], g, rtol=1e-8, atol=1e-12, msg=lambda s: f"{k}: {s}")


# ----- the training pools: cached m_i rendered in one raster call vs render_ld per (view, level) -----------------
def _pool_scene(device: str, per_gaussian: bool, n: int):
    """test_visible_field's scene (Gaussians behind the camera, off the image, below the 1/255 cut: the reference's
    visible-only field path really skips some) with 3 levels of d = 16, and random mask rows (-1 = none)."""
    from pipeline.models.field import GaussianFeatureField, PerGaussianFeatures
    from tests.train.test_visible_field import _scene

    gauss, K, w2c = _scene(n, device)
    gauss = {k: v.detach() for k, v in gauss.items()}
    torch.manual_seed(4)
    if per_gaussian:  # the "w/o GFF" ablation: the codes are the Gaussians' own array
        gauss["ld_features"] = torch.randn(n, 3, 16, device=device)
        field = PerGaussianFeatures(3, 16)
    else:
        field = GaussianFeatureField(n_freqs=4, width=32, layers=3, n_levels=3, dim=16).to(device).eval()
        field.set_bounds(gauss["means"])
    rows = np.random.default_rng(0).integers(-1, 40, size=(2, 3, 36, 48)).astype(np.int32)  # [V, L, H, W]
    return gauss, field, K, w2c, rows


def _check_pools(device: str, per_gaussian: bool, n: int) -> None:
    """The maps to 1e-5 (fp32; measured: bit-identical on CPU); the pools' rows exactly (the pixel draw depends on
    the masks only) and their fp16 LD values to one fp16 step (2^-10 relative): equal maps give equal pools, but a
    last-bit fp32 difference (cuBLAS picks GEMM kernels by shape: 16 vs 48 output rows, n_vis vs N inputs) may
    round to the neighbouring fp16 number, which no absolute 1e-5 can cover at |x| ~ 0.3."""
    from pipeline.render.scene import gaussian_ld_features, render_ld, render_ld_levels
    from pipeline.train.stage2 import build_pools

    gauss, field, K, w2c, rows = _pool_scene(device, per_gaussian, n)
    with torch.no_grad():
        maps = render_ld_levels(gauss, gaussian_ld_features(gauss, field), K, w2c, 48, 36)  # [2, 3, 36, 48, 16]
        for li in range(3):
            ref = render_ld(gauss, field, K, w2c, 48, 36, li)  # [2, 36, 48, 16]
            assert float(ref.abs().max()) > 0.05
            print(f"{device} level {li}: max |one raster - render_ld| = {float((maps[:, li] - ref).abs().max()):.3g}")
            torch.testing.assert_close(maps[:, li], ref, rtol=0, atol=1e-5)
    args = (gauss, field, ("s", "m", "l"), K, w2c, 48, 36, rows, [1, 0], 300, 7)
    fast, slow = build_pools(*args), build_pools(*args, reference=True)
    assert [p.name for p in fast] == [p.name for p in slow] == ["s", "m", "l"]
    for a, b in zip(fast, slow):
        assert a.ld.shape == b.ld.shape == (600, 16) and a.ld.dtype == np.float16
        np.testing.assert_array_equal(a.row, b.row)
        print(f"{device} pool {a.name}: {int((a.ld != b.ld).sum())} of {a.ld.size} fp16 values differ")
        np.testing.assert_allclose(a.ld.astype(np.float32), b.ld.astype(np.float32), rtol=2**-10, atol=1e-5)


@pytest.mark.parametrize("per_gaussian", [False, True], ids=["field", "per_gaussian"])
def test_pools_from_cached_codes_equal_per_level_render_ld(per_gaussian):
    _check_pools("cpu", per_gaussian, 600)


@pytest.mark.gpu
@pytest.mark.parametrize("per_gaussian", [False, True], ids=["field", "per_gaussian"])
def test_pools_from_cached_codes_equal_per_level_render_ld_cuda(per_gaussian):
    """The same on CUDA, where both paths rasterize with gsplat (the 48 channels in its chunks of 32 and 16)."""
    _check_pools("cuda", per_gaussian, 20_000)


def test_stage1_eval_ld_cosine_equals_per_level_render_ld():
    """evaluate_views renders each view's levels in one call from cached codes; its pooled LD cosines must be the
    ones render_ld per (view, level) gives (a level without masks in a view is skipped there)."""
    from pipeline.render.scene import render_ld
    from pipeline.train.stage1_eval import evaluate_views

    gauss, field, K, w2c, rows = _pool_scene("cpu", False, 600)
    rows[1, 2] = -1  # view 1 has no mask at level l
    ld_index = torch.as_tensor(rows)  # [V, L, H, W]
    codes = torch.nn.functional.normalize(torch.randn(40, 16, generator=torch.Generator().manual_seed(5)), dim=-1)
    images = torch.zeros(2, 36, 48, 3, dtype=torch.uint8)
    got = evaluate_views(gauss, field, images, K, w2c, ld_index, codes, np.array([0, 1]), ["s", "m", "l"])
    for li, name in enumerate(["s", "m", "l"]):
        cos = []
        for v in (0, 1):
            valid = ld_index[v, li] >= 0
            if valid.any():
                pred = render_ld(gauss, field, K[v:v + 1], w2c[v:v + 1], 48, 36, li)[0].detach()  # [H, W, d]
                cos.append(torch.nn.functional.cosine_similarity(pred[valid], codes[ld_index[v, li][valid].long()],
                                                                 dim=-1, eps=1e-8))
        want = float(torch.cat(cos).mean())
        assert abs(want) > 1e-3
        assert got[f"ld_cos_{name}"] == pytest.approx(want, abs=1e-6)
    assert got["ld_cos"] == pytest.approx(np.mean([got[f"ld_cos_{n}"] for n in "sml"]), abs=1e-12)
