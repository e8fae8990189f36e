"""`opengaff view`'s logic without a browser (pipeline/query/viewer.py) on the trained demo scene: the camera conversion,
each display mode against the library's renders and `ask`'s files, the query state, stale-pose dropping and the
one-line errors."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.cli import main
from pipeline.core.context import make_context
from pipeline.preprocess.embedding import EmbedConfig
from pipeline.query.answer import QueryConfig
from pipeline.query.viewer import (
    LatestSlot,
    QueryState,
    ViserCamera,
    camera_to_view,
    load_scene,
    render_size,
    start_pose,
    view_to_camera,
)

ROOT = Path(__file__).resolve().parents[1]


def _ctx(stage: str = "view"):
    import importlib

    mod = importlib.import_module(f"stages.{stage}")
    return make_context(mod.NAME, mod.NAMESPACES, "demo", None, ROOT / "params.yaml", ROOT)


@pytest.fixture(scope="module")
def scene():
    ctx = _ctx()
    if not (ctx.paths.store("stage2") / "zarr.json").is_file():
        pytest.skip("the demo scene is not trained here (run `dvc repro` first)")
    return load_scene(ctx.paths, ctx.get("query", QueryConfig), ctx.get("embed", EmbedConfig), ctx.base.seed, "cpu")


@pytest.fixture(scope="module")
def asked(scene, tmp_path_factory):
    """`opengaff ask demo "white plate"`'s files (the first eval view, as the viewer starts)."""
    from stages.ask import ask

    out = tmp_path_factory.mktemp("ask")
    ask(_ctx("ask"), "white plate", None, out)
    return out, json.loads((out / "answer.json").read_text())


def _start(scene):
    W, H = scene.size
    return scene.start.astype(np.float32), scene.start_K.astype(np.float32), W, H


def test_camera_round_trip_reproduces_the_eval_view(scene):
    w2c, K, W, H = _start(scene)
    cam = view_to_camera(w2c, K, W, H)
    w2c2, K2 = camera_to_view(cam, W, H)
    np.testing.assert_allclose(w2c2, w2c, atol=1e-5)
    np.testing.assert_allclose(K2, K, atol=1e-3)  # the demo's principal point is the image centre
    # the orbit pose viser resolves (z = look_at - position, y = -up made perpendicular to z) is the same camera
    pos, look, up = start_pose(w2c, scene.up, scene.center)
    z = (look - pos) / np.linalg.norm(look - pos)
    y = -(up - (up @ z) * z)
    y /= np.linalg.norm(y)
    R = np.stack([np.cross(y, z), y, z], axis=1)
    np.testing.assert_allclose(R, w2c[:3, :3].T, atol=1e-5)
    np.testing.assert_allclose(pos, cam.position, atol=1e-5)
    # and the frame rendered from the converted camera is the library's render of the eval view
    core = scene.core
    core.query.update(text="")
    frame = core.camera_frame("RGB", cam)
    assert render_size(W, H, core.max_side) == (W, H)
    sq = core.sq
    ref = sq.rgb(torch.as_tensor(K)[None], torch.as_tensor(w2c)[None], W, H)
    np.testing.assert_array_equal(frame, ref)


def test_render_size_keeps_the_canvas_aspect_under_the_cpu_cap():
    assert render_size(1000, 600, 320) == (320, 192)
    assert render_size(200, 100, 320) == (200, 100)


def test_heatmap_frame_equals_asks_heatmap(scene, asked):
    """At ask's level and view, the viewer's heatmap is pixel for pixel ask's heatmap.png (one library path)."""
    from PIL import Image

    out, ans = asked
    core = scene.core
    core.query.update(text="white plate", level=ans["level"])
    w2c, K, W, H = _start(scene)
    frame = core.frame("Relevancy heatmap", w2c, K, W, H)
    np.testing.assert_array_equal(frame, np.asarray(Image.open(out / "heatmap.png").convert("RGB")))
    # another text at the same pose reuses the pose's renders; coming back gives the same frame again
    core.query.update(text="red apple")
    other = core.frame("Relevancy heatmap", w2c, K, W, H)
    assert not np.array_equal(other, frame)
    core.query.update(text="white plate")
    np.testing.assert_array_equal(core.frame("Relevancy heatmap", w2c, K, W, H), frame)
    core.query.update(level="auto")


def test_ply_export_equals_asks_file(scene, asked, tmp_path):
    out, ans = asked
    core = scene.core
    core.query.update(text="white plate", level="auto", threshold=core.sq.cfg.selection.gap)
    assert core.query.answer.matched and core.query.answer.n_selected == ans["n_selected"] > 0
    n = core.export_ply(tmp_path / "v.ply")
    assert n == ans["n_selected"]
    assert (tmp_path / "v.ply").read_bytes() == (out / "selected.ply").read_bytes()
    # the highlight mode draws exactly the selection mask ask renders
    from PIL import Image

    w2c, K, W, H = _start(scene)
    sel = core.frame("Selected Gaussians", w2c, K, W, H)
    assert np.array_equal(sel, np.asarray(Image.open(out / "overlay3d.png").convert("RGB")))


def test_absent_word_is_no_match_everywhere(scene, tmp_path):
    core = scene.core
    core.query.update(text="giraffe", level="auto")
    a = core.query.answer
    assert not a.matched and a.n_selected == 0
    assert "no match" in a.status(core.sq.cfg.selection.no_match)
    w2c, K, W, H = _start(scene)
    assert np.array_equal(core.frame("Selected Gaussians", w2c, K, W, H), core.frame("RGB", w2c, K, W, H))
    assert core.export_ply(tmp_path / "e.ply") == 0
    from pipeline.scene.ply import read_gaussian_ply

    assert len(read_gaussian_ply(tmp_path / "e.ply")["means"]) == 0


def test_text_is_encoded_only_when_it_changes(scene):
    q = scene.core.query
    q.update(text="red apple", level="auto")
    n = q.n_encodes
    assert not q.update(text="red apple")  # same text: nothing to redo
    assert q.update(threshold=0.4)
    wide = q.answer.n_selected
    assert q.update(threshold=0.05)
    narrow = q.answer.n_selected
    assert q.update(level=q.levels[0]) and q.answer.level == 0
    assert q.n_encodes == n, "threshold/level changes must not re-encode the text"
    assert wide > narrow > 0
    q.update(text=" red apple  ")  # surrounding whitespace only
    assert q.n_encodes == n
    q.update(text="green apple")
    assert q.n_encodes == n + 1
    with pytest.raises(ValueError):
        q.update(level="xl")


def test_query_selection_level_starts_the_level_control():
    """query.selection.level is what the viewer starts with (not silently "auto"); the control changes it."""
    from types import SimpleNamespace

    from pipeline.query.scores import Selection3DConfig

    def state(level):
        return QueryState(SimpleNamespace(cfg=QueryConfig(selection=Selection3DConfig(level=level))), ["s", "m", "l"])

    assert state(None).level == "auto" and state(1).level == "m"
    assert state(1).selection_config().level == 1 and state(None).selection_config().level is None
    with pytest.raises(ValueError, match="only 3 levels"):
        state(3)


def test_latest_slot_drops_stale_poses():
    slot = LatestSlot()
    for i in range(5):
        slot.put(i)
    assert slot.take(0.1) == 4 and slot.dropped == 4
    assert slot.take(0.01) is None
    # a slow consumer sees only the newest of a burst, and every pose it skips is counted
    seen = []

    def consume():
        while (x := slot.take()) is not None:
            seen.append(x)
            time.sleep(0.05)

    t = threading.Thread(target=consume)
    t.start()
    for i in range(100, 120):
        slot.put(i)
        time.sleep(0.005)
    time.sleep(0.2)
    slot.close()
    t.join(2)
    assert seen[-1] == 119 and len(seen) < 20 and len(seen) + slot.dropped == 4 + 20


def _err(capsys, argv) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_bad_input_is_one_line_and_exit_2(capsys, tmp_path):
    assert "nosuch" in _err(capsys, ["view", "nosuch"])
    (tmp_path / "params.yaml").write_text((ROOT / "params.yaml").read_text())
    assert "scene not found" in _err(capsys, ["view", "demo", "--root", str(tmp_path), "--params",
                                              str(tmp_path / "params.yaml")])
    (tmp_path / "data" / "scenes" / "demo").mkdir(parents=True)  # scene there, stages not run
    assert "views.zarr" in _err(capsys, ["view", "demo", "--root", str(tmp_path), "--params",
                                         str(tmp_path / "params.yaml")])
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert f"127.0.0.1:{port}" in _err(capsys, ["view", "demo", "--port", str(port), "--root", str(ROOT),
                                                     "--params", str(ROOT / "params.yaml")])


def test_camera_conversion_of_an_arbitrary_pose():
    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    cam = ViserCamera(q / np.linalg.norm(q), rng.normal(size=3), 0.9, 640, 480)
    w2c, K = camera_to_view(cam, 320, 240)
    back = view_to_camera(w2c, K, 320, 240)
    assert np.allclose(back.wxyz, cam.wxyz, atol=1e-6) or np.allclose(back.wxyz, -cam.wxyz, atol=1e-6)
    np.testing.assert_allclose(back.position, cam.position, atol=1e-5)
    assert back.fov == pytest.approx(0.9, abs=1e-6)
