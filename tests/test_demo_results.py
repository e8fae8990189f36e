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


LERF_SCENES = ("demo", "eval_mixed", "eval_large")  # params.yaml: three layouts and object sets, demo profile
# floors under the figures measured on the 2-core CPU (BENCHMARKS.md "Right answers"; seeds 0-2 on demo): ceilings
# 2D 0.82-0.87, 3D 0.87-0.90; of ceiling 2D 0.95-0.99, 3D 0.92-0.99; 3D mIoU 0.80-0.89, Acc@0.25 0.98-1.0
CEIL_2D, CEIL_3D = 0.75, 0.80
OF_CEIL_2D, OF_CEIL_3D = 0.88, 0.85
MIN_3D, MIN_ACC25 = 0.75, 0.9


def _metrics(root: Path, scene: str) -> dict:
    return json.loads((root / "data" / "metrics" / f"{scene}.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("scene", LERF_SCENES)
def test_lerf_scene_quality_against_its_ceiling(demo, scene):
    """Every generated LERF-layout scene: >= 60 (frame, query) pairs on held-out views, the protocol's ceiling on
    perfect features, and the trained answers measured against it (thresholds: BENCHMARKS.md "Right answers")."""
    m = _metrics(demo, scene)
    assert m["lerf2d"]["n_pairs"] >= 60 and m["lerf3d"]["n_pairs"] >= 60
    c = m["ceiling"]
    assert c["lerf3d"]["acc_25"] == 1.0, c  # every present object is found with perfect features
    assert c["lerf3d"]["miou"] >= CEIL_3D and c["lerf2d"]["miou"] >= CEIL_2D, c
    assert m["of_ceiling"]["lerf3d_miou"] >= OF_CEIL_3D, m["of_ceiling"]
    assert m["of_ceiling"]["lerf2d_miou"] >= OF_CEIL_2D, m["of_ceiling"]
    assert m["lerf3d"]["miou"] >= MIN_3D and m["lerf3d"]["acc_25"] >= MIN_ACC25, m["lerf3d"]
    nm = m["no_match"]  # phrases sharing no word with the scene: each "no match", nothing selected
    assert nm["n_phrases"] >= 30 and nm["n_no_match"] == nm["n_phrases"] and nm["gaussians_selected"] == 0, nm
    assert nm["max_relevancy"] < 0.5, nm


@pytest.mark.slow
def test_demo_3d_miou_does_not_regress(demo):
    """The demo's 3D mIoU may not drop more than 0.05 below the committed value (git HEAD's data/metrics)."""
    r = subprocess.run(["git", "show", "HEAD:data/metrics/demo.json"], cwd=demo, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    committed = json.loads(r.stdout)["lerf3d"]["miou"]
    now = _metrics(demo, "demo")["lerf3d"]["miou"]
    assert now >= committed - 0.05, (now, committed)


@pytest.mark.slow
def test_ask_says_no_match_and_finds_what_is_there(demo, tmp_path):
    """`opengaff ask`: an absent phrase prints "no match" and writes empty masks; a present one selects Gaussians."""
    import numpy as np
    from PIL import Image

    env = dict(os.environ, OPENGAFF_PLAIN_PROGRESS="1")
    for text, present in (("spaceship", False), ("white plate", True)):
        out = tmp_path / text.replace(" ", "_")
        r = subprocess.run([str(BIN / "opengaff"), "ask", "demo", text, "--out", str(out)], cwd=demo, env=env,
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-2000:]
        ans = json.loads((out / "answer.json").read_text())
        m2, m3 = (np.asarray(Image.open(out / f"mask{k}.png")) > 0 for k in ("2d", "3d"))
        if present:
            assert ans["matched"] and ans["n_selected"] > 0 and m2.any() and m3.any(), ans
        else:
            assert "no match" in r.stdout and not ans["matched"] and ans["n_selected"] == 0, (r.stdout, ans)
            assert not m2.any() and not m3.any()


@pytest.mark.slow
def test_demo_pictures_and_points(demo):
    m = _metrics(demo, "demo")
    assert m["points"]["scene"]["miou"] >= 0.60, m["points"]
    pictures = sorted((demo / "data" / "artifacts" / "demo" / "pictures").glob("frame_*.png"))
    assert [p.stem for p in pictures] == [f"frame_{i:05d}" for i in range(1, 41, 5)]  # the held-out label frames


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
    from pipeline.core.schemas import VIEWS
    from pipeline.core.store import open_store
    from pipeline.models.trained import load_decoders, load_stage1
    from pipeline.query.scores import commutation_check
    from pipeline.render.scene import gaussian_ld_features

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
