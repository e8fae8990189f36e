"""`opengaff ask` on a small hand-built trained scene: its 2D answer is the one the metrics score under the configured
protocol and threshold, and its 3D answer is the query stage's (pipeline.query.answer.answer_view)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import yaml
from PIL import Image

from pipeline.core.context import make_context
from pipeline.core.schemas import STAGE1, STAGE2, VIEWS
from pipeline.core.store import write_store
from pipeline.metrics.lerf2d import evaluate_query_2d
from pipeline.models.attention import CodebookAttention, DecoderState
from pipeline.models.trained import decoder_states_to_arrays, load_decoders, load_stage1
from pipeline.preprocess.encoders.oracle import OracleText
from pipeline.query.answer import QueryConfig, SceneQuerier, answer_view
from pipeline.scene.labels import CategoryGT
from stages import ask as ask_stage

NAMES = ("red apple", "blue mug")  # object 0 left, object 1 right
W, H, D, SCENE = 40, 30, 64, "t"


def _decoder(codes: np.ndarray, scale: float) -> CodebookAttention:
    """Attention whose logits are scale * m over the codes (d = d_h = K): m = e_k picks code k."""
    K = len(codes)
    mod = CodebookAttention(K, D, K, d_h=K, codebook_init=codes)
    with torch.no_grad():
        mod.q.weight.copy_(scale * torch.eye(K))
        mod.q.bias.zero_()
        mod.k.weight.copy_(torch.linalg.pinv(torch.as_tensor(codes)).T)           # K(S) = I
        mod.k.bias.zero_()
    return mod


def _scene(root: Path, metrics: dict) -> Path:
    """views.zarr (one view), stage1.zarr (two blobs of Gaussians, per-Gaussian LD features), stage2.zarr (two
    levels of peaked attention over the oracle image features of NAMES) and a params.yaml."""
    g = torch.Generator().manual_seed(0)
    n = 30
    means = torch.cat([(torch.rand(2 * n, 2, generator=g) - 0.5) * 0.5, 3 + 0.2 * torch.rand(2 * n, 1, generator=g)], 1)
    means[:n, 0] -= 0.6
    means[n:, 0] += 0.6
    obj = torch.tensor([0] * n + [1] * n)
    ld = torch.stack([3.0 * F.one_hot(obj, 2), 1.0 * F.one_hot(obj, 2)], 1).float()  # [N, L=2, d=2]
    art = root / "data" / "artifacts" / SCENE
    gauss = {"means": means.numpy(), "quats": np.tile([1.0, 0, 0, 0], (2 * n, 1)).astype(np.float32),
             "scales": np.full((2 * n, 3), np.log(0.12), np.float32), "opacities": np.full(2 * n, 2.0, np.float32),
             "sh0": torch.rand(2 * n, 1, 3, generator=g).numpy(), "shN": np.zeros((2 * n, 3, 3), np.float32),
             "sem_opacities": np.full(2 * n, 2.0, np.float32), "ld_features": ld.numpy(),
             "sem_support": np.ones(2 * n, np.float32)}
    write_store(art / "stage1.zarr", STAGE1, gauss, stage="test", params={},
                attrs={"scene": SCENE, "levels": ["s", "m"], "scene_scale": 1.0})
    codes = OracleText(dim=D, seed=0).encode_image_names(list(NAMES)).astype(np.float32)  # [2, D]
    states = {lv: DecoderState.from_module(_decoder(codes, s)) for lv, s in (("s", 8.0), ("m", 2.0))}
    arrays, meta = decoder_states_to_arrays(states)
    write_store(art / "stage2.zarr", STAGE2, {"usage": np.zeros((2, 2), np.int64), **arrays}, stage="test",
                params={}, attrs={"scene": SCENE, "levels": ["s", "m"], "decoders": meta})
    K = np.array([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]], np.float32)
    write_store(art / "views.zarr", VIEWS, {
        "names": ["v0.png"], "images": np.zeros((1, H, W, 3), np.uint8), "K": K[None], "w2c": np.eye(4)[None]
        .astype(np.float32), "train": np.array([True]), "eval": np.array([True]),
        "points_xyz": means.numpy()[:5], "points_rgb": np.zeros((5, 3), np.uint8)}, stage="test", params={},
        attrs={"scene": SCENE, "kind": "lerf"})
    ns = ("base", "query", "embed", "metrics")
    doc = {"scenes": {SCENE: "p"}, "base": {"seed": 0, "device": "cpu"}, "query": {},
           "embed": {"backend": "oracle", "oracle_dim": D}, "metrics": metrics,
           "profiles": {"p": {k: {} for k in ns}}}
    (root / "params.yaml").write_text(yaml.safe_dump(doc))
    return root / "params.yaml"


@pytest.mark.parametrize("protocol, thresh", [("langsplat", 0.4), ("langsplatv2", 0.7)])
def test_ask_answers_with_the_configured_protocol_and_threshold(tmp_path, protocol, thresh):
    params = _scene(tmp_path, {"protocol": protocol, "mask_thresh": thresh})
    ctx = make_context(ask_stage.NAME, ask_stage.NAMESPACES, SCENE, None, params, tmp_path)
    out = tmp_path / "out"
    ask_stage.ask(ctx, "red apple", None, out)
    ans = json.loads((out / "answer.json").read_text())
    mask2d = np.asarray(Image.open(out / "mask2d.png")) > 0
    mask3d = np.asarray(Image.open(out / "mask3d.png")) > 0
    # the library's answer at that view, scored as the metrics score it
    art = tmp_path / "data" / "artifacts" / SCENE
    model = load_stage1(art / "stage1.zarr", "cpu")
    levels, decoders, _ = load_decoders(art / "stage2.zarr", "cpu")
    sq = SceneQuerier(model, decoders, OracleText(dim=D, seed=0), QueryConfig(), "cpu")
    K = torch.tensor([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])[None]
    a = answer_view(sq, ["red apple"], K, torch.eye(4)[None], W, H)
    r = a.relevancy[:, 0].numpy()                                                  # [L, H, W]
    scored = evaluate_query_2d(r, CategoryGT("red apple", np.zeros((H, W), bool), np.zeros((0, 4))), protocol,
                               thresh)
    assert ans["matched"] and ans["level"] == levels[scored.level]
    assert mask2d.any() and np.array_equal(mask2d, scored.pred_mask)
    assert np.array_equal(mask3d, a.pred3d[0].numpy()) and ans["n_selected"] == int(a.selection.selected[0].sum())
    assert mask3d[:, :W // 2].sum() > 10 * mask3d[:, W // 2:].sum()                 # the apple is on the left
    other = "langsplatv2" if protocol == "langsplat" else "langsplat"
    assert not np.array_equal(mask2d, evaluate_query_2d(r, CategoryGT("x", mask2d, np.zeros((0, 4))), other,
                                                        0.4 if thresh == 0.7 else 0.7).pred_mask)
