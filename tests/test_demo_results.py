"""The embedded demo scene end to end (oracle backends, CPU): the figures `dvc repro` produces are above
thresholds set from measurement (see the comments), and attention commutes with rasterization on it.

CI runs `dvc repro` before the tests; on a workspace that is not up to date this test runs it first.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def demo() -> Path:
    env = dict(os.environ, DVC_NO_ANALYTICS="1", OPENGAFF_PLAIN_PROGRESS="1",
               PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    st = subprocess.run([str(BIN / "dvc"), "status", "--json"], cwd=ROOT, env=env, capture_output=True, text=True)
    if st.returncode != 0 or json.loads(st.stdout or "{}"):
        r = subprocess.run([str(BIN / "dvc"), "repro"], cwd=ROOT, env=env, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-3000:]
    return ROOT


@pytest.mark.slow
def test_stage1_quality(demo):
    m = json.loads((demo / "data" / "metrics" / "demo.stage1.json").read_text())
    # measured on the 3 held-out views after 600 CPU iterations: PSNR 22.95 dB, SSIM 0.820, LD cosine 0.957
    assert m["psnr"] >= 21.0 and m["ssim"] >= 0.75 and m["ld_cos"] >= 0.90, m


@pytest.mark.slow
def test_benchmark_metrics(demo):
    m = json.loads((demo / "data" / "metrics" / "demo.json").read_text())
    # measured: 2D mIoU 0.42, localization 0.42, 3D mIoU 0.28, Acc@0.25 0.38, point mIoU 0.76 (24 queries)
    assert m["lerf2d"]["n_pairs"] == 24 and m["lerf3d"]["n_pairs"] == 24
    assert m["lerf2d"]["miou"] >= 0.30 and m["lerf2d"]["loc_acc"] >= 0.30, m["lerf2d"]
    assert m["lerf3d"]["miou"] >= 0.20 and m["lerf3d"]["acc_25"] >= 0.25, m["lerf3d"]
    assert m["points"]["scene"]["miou"] >= 0.60, m["points"]
    pictures = sorted((demo / "data" / "artifacts" / "demo" / "pictures").glob("*.png"))
    assert [p.stem for p in pictures] == ["frame_00005", "frame_00013", "frame_00021"]


@pytest.mark.slow
def test_scannet_point_benchmark(demo):
    """The synthetic ScanNet-layout room through the frozen-point protocol (19/15/10 NYU40 lists)."""
    m = json.loads((demo / "data" / "metrics" / "demo_scannet.json").read_text())
    # measured: mIoU 0.84, mAcc 0.87 on all three lists (the room's classes wall/floor/bed/chair/table/door are in
    # all of them); before the protocol's opacity filter excluded points it was 0.51 / 0.52
    for n in (19, 15, 10):
        pm = m["points"][f"scannet{n}"]
        assert pm["miou"] >= 0.65 and pm["macc"] >= 0.65, pm
    assert set(m["points"]["scannet10"]["per_class"]) == {"wall", "floor", "bed", "chair", "table", "door"}
    art = demo / "data" / "artifacts" / "demo_scannet" / "pictures"
    assert (art / "points_scannet19_pred.ply").is_file() and (art / "points_scannet19_gt.ply").is_file()


@pytest.mark.slow
def test_attention_commutes_with_rasterization(demo):
    """Attention of the rendered LD map vs rendering of per-Gaussian attended features, on a demo eval view.

    Tolerance: mean cosine >= 0.9 over pixels with alpha > 0.5 (attention is softmax, not linear; it commutes
    exactly only where one Gaussian dominates a pixel or the attention is one-hot).
    """
    from pipeline.query import commutation_check
    from pipeline.schemas import VIEWS
    from pipeline.store import open_store
    from pipeline.trained import load_decoders, load_stage1
    from pipeline.train.stage1 import gaussian_ld_features

    art = demo / "data" / "artifacts" / "demo"
    views = open_store(art / "views.zarr", VIEWS)
    model = load_stage1(art / "stage1.zarr", "cpu")
    _, decoders, _ = load_decoders(art / "stage2.zarr", "cpu")
    g = model.gaussians
    m = gaussian_ld_features(g, model.field)[:, 2]  # level l
    v = 4
    with torch.no_grad():
        c = commutation_check(g["means"], g["quats"], torch.exp(g["scales"]), torch.sigmoid(g["sem_opacities"]), m,
                              decoders[2], torch.as_tensor(views["w2c"][v]), torch.as_tensor(views["K"][v]),
                              views.sizes["W"], views.sizes["H"])
    print(f"commutation cosine on demo view {v}: {c:.4f}")
    assert c >= 0.9
