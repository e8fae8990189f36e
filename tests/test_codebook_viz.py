"""pipeline.metrics.codebook_viz: purity on constructed attention, the figure, the driver pieces on a tiny model, and
`opengaff codebook-viz` on stores written from that model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.core.errors import ParamError
from pipeline.metrics.codebook_viz import (
    codebook_figure,
    object_mass,
    object_mass_reference,
    purity_from_mass,
    purity_over_views,
    purity_table,
    top_entries,
    view_attention,
)
from pipeline.models.attention import CodebookAttention, MLPDecoder


def _objects(n_obj: int = 3, px: int = 10) -> torch.Tensor:
    return torch.arange(1, n_obj + 1).repeat_interleave(px)  # [n_obj * px], equal sizes


def test_one_hot_attention_per_object_is_pure():
    obj = _objects()
    attn = torch.nn.functional.one_hot(obj - 1 + 2, 6).double()  # object o -> entry o + 1 (entries 0, 1, 5 unused)
    p = purity_from_mass(object_mass(attn, obj, 3))
    np.testing.assert_array_equal(p.purity[[2, 3, 4]], 1.0)
    assert np.isnan(p.purity[[0, 1, 5]]).all() and (p.mass[[0, 1, 5]] == 0).all()
    assert p.overall == 1.0 and p.dominant[[2, 3, 4]].tolist() == [1, 2, 3]


def test_uniform_attention_gives_one_over_n_objects():
    obj = _objects(4)
    obj = torch.cat([obj, torch.zeros(7, dtype=torch.long)])  # background pixels are not counted
    attn = torch.full((len(obj), 5), 0.2, dtype=torch.float64)
    p = purity_from_mass(object_mass(attn, obj, 4))
    np.testing.assert_allclose(p.purity, 0.25)
    assert p.overall == pytest.approx(0.25)


def test_object_mass_matches_reference_and_top_entries():
    g = torch.Generator().manual_seed(0)
    attn = torch.softmax(torch.randn(50, 7, generator=g), -1)
    obj = torch.randint(0, 4, (50,), generator=g)
    m = object_mass(attn, obj, 3)
    torch.testing.assert_close(m, object_mass_reference(attn, obj, 3))
    torch.testing.assert_close(m.sum(), torch.tensor(50.0, dtype=torch.float64))  # rows of A sum to 1
    top = top_entries(m, 2, 3)
    assert top == np.argsort(-m[2].numpy(), kind="stable")[:3].tolist()


def test_codebook_figure_has_a_row_per_visible_object():
    H, W = 12, 16
    obj = np.zeros((H, W), np.int64)
    obj[:, :5], obj[:, 8:12] = 1, 3
    attn = np.zeros((H, W, 4))
    attn[..., 0] = 1.0
    attn[obj == 1] = [0, 1, 0, 0]
    attn[obj == 3] = [0, 0, 0.7, 0.3]
    rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    pic = codebook_figure(rgb, attn, obj, {1: "apple", 3: "mug"}, k=2)
    bar = (pic.shape[0] // 2) - H  # two rows of captioned tiles
    assert pic.dtype == np.uint8 and pic.shape[1] == 5 * W and pic.shape[0] == 2 * (H + bar)
    with pytest.raises(ParamError, match="no GT object"):
        codebook_figure(rgb, attn, np.zeros_like(obj), {})


def _tiny_model():
    """30 Gaussians (raw parameters, as stored), a one-level field, a 5-entry codebook decoder, one camera and the
    GT objects of two 16x12 views (left half object 1, right half object 2)."""
    from pipeline.models.field import GaussianFeatureField

    torch.manual_seed(0)
    N = 30
    g = {"means": torch.randn(N, 3) * 0.3, "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(N, 1),
         "scales": torch.full((N, 3), -2.0), "opacities": torch.full((N,), 2.0), "sh0": torch.zeros(N, 1, 3),
         "shN": torch.zeros(N, 0, 3), "sem_opacities": torch.full((N,), 2.0)}
    field = GaussianFeatureField(2, 8, 2, 1, 4).eval()
    dec = CodebookAttention(4, 8, 5, d_h=8)
    K = torch.tensor([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    w2c = torch.eye(4)
    w2c[2, 3] = 3.0
    obj = np.zeros((2, 12, 16), np.int64)
    obj[:, :, :8], obj[:, :, 8:] = 1, 2
    return g, field, dec, K, w2c, obj


def test_purity_over_views_on_a_tiny_model():
    g, field, dec, K, w2c, obj = _tiny_model()
    p, m = purity_over_views(g, field, dec, K[None].repeat(2, 1, 1), w2c[None].repeat(2, 1, 1), obj, 0, 2)
    assert m.shape == (3, 5) and m[1:].sum() == pytest.approx(2 * 12 * 16)
    assert np.all((p.purity >= 0.5 - 1e-9) & (p.purity <= 1.0 + 1e-9))  # two objects: purity in [1/2, 1]
    assert "mass-weighted mean" in purity_table(p, {1: "a", 2: "b"}, "l")
    with pytest.raises(ParamError, match="no codebook attention"):
        view_attention(g, field, MLPDecoder(4, 8, 16), K, w2c, 16, 12, 0)


def _write_scene(root, g, field, dec, K, w2c, obj):
    """data/artifacts/tiny/{views,stage1,stage2}.zarr and data/scenes/tiny/oracle/ of the tiny model."""
    import json

    from PIL import Image

    from pipeline.core.schemas import STAGE1, STAGE2, VIEWS
    from pipeline.core.store import write_store
    from pipeline.models.attention import DecoderState
    from pipeline.models.trained import decoder_states_to_arrays

    art, oracle = root / "data" / "artifacts" / "tiny", root / "data" / "scenes" / "tiny" / "oracle"
    V, H, W = obj.shape
    rgb = np.random.default_rng(0).integers(0, 255, (V, H, W, 3), dtype=np.uint8)
    write_store(art / "views.zarr", VIEWS, {
        "names": ["a.png", "b.png"], "images": rgb, "K": K[None].repeat(V, 1, 1).numpy(),
        "w2c": w2c[None].repeat(V, 1, 1).numpy(), "train": np.array([True, False]), "eval": np.array([False, True]),
        "points_xyz": np.zeros((1, 3), np.float32), "points_rgb": np.zeros((1, 3), np.uint8)},
        stage="import", params={}, attrs={"scene": "tiny", "kind": "lerf"})
    write_store(art / "stage1.zarr", STAGE1,
                {**{k: v.numpy() for k, v in g.items()}, **{f"field.{k}": v for k, v in field.state_arrays().items()}},
                stage="stage1", params={}, attrs={"scene": "tiny", "levels": ["l"], "scene_scale": 1.0})
    arrays, meta = decoder_states_to_arrays({"l": DecoderState.from_module(dec)})
    write_store(art / "stage2.zarr", STAGE2, {"usage": np.zeros((1, 5), np.int64), **arrays},
                stage="stage2", params={}, attrs={"scene": "tiny", "levels": ["l"], "decoders": meta})
    (oracle / "masks").mkdir(parents=True)
    for name, m in zip("ab", obj):
        Image.fromarray(m.astype(np.uint8)).save(oracle / "masks" / f"{name}.png")
    (oracle / "objects.json").write_text(json.dumps({"objects": [{"id": 1, "name": "apple"}, {"id": 2, "name": "mug"}]}))


def test_codebook_viz_command_on_stores(tmp_path, monkeypatch, opengaff):
    g, field, dec, K, w2c, obj = _tiny_model()
    _write_scene(tmp_path, g, field, dec, K, w2c, obj)
    monkeypatch.chdir(tmp_path)  # the command reads data/ of the working folder
    code, out, err = opengaff("codebook-viz", "tiny", "--views", "all", "--k", "1", "--out", "viz")
    assert code == 0, err
    p, _ = purity_over_views(g, field, dec, K[None].repeat(2, 1, 1), w2c[None].repeat(2, 1, 1), obj, 0, 2)
    assert (tmp_path / "viz" / "purity_l.md").read_text() == purity_table(p, {1: "apple", 2: "mug"}, "l")
    assert out.strip() == f"wrote viz/codebook_b_l.png and viz/purity_l.md; mean purity {p.overall:.3f}"  # eval view
    from PIL import Image

    pic = np.asarray(Image.open(tmp_path / "viz" / "codebook_b_l.png"))
    assert pic.shape[1] == 3 * 16  # object tile + one entry's (heatmap, RGB) per row
    for args, needle in ((["--view", "c.png"], "--view: 'c.png' is not a view of tiny (e.g. a.png)"),
                         (["--level", "s"], "--level: 's' is not a trained level (['l'])"),
                         (["--k", "0"], "--k: must be >= 1, got 0")):
        code, _, err = opengaff("codebook-viz", "tiny", *args)
        assert code == 2 and err.splitlines() == [f"opengaff: error: {needle}"]
    code, _, err = opengaff("codebook-viz", "tiny", "--views", "some")
    assert code == 2 and err.startswith("opengaff codebook-viz: error: Invalid value for '--views'")
