"""Broken inputs through the CLI: one line on stderr naming the file and the field, a non-zero exit code, no
traceback, and nothing written to the artifact folder. Label categories never escape the output folder, and a
pickle planted as a checkpoint is never executed.

The cases run concurrently (two at a time) in a module fixture; each test then checks one case's outcome.
"""

from __future__ import annotations

import json
import pickle
import shutil
import subprocess
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from PIL import Image

from tests.reliability.conftest import SCENE, cli, hash_tree, leftovers, ok, snapshot, tiny_doc, write_params

BAD = "bad"  # the scene name of the import cases (a copy of the reference's synthetic scene)
LABEL = f"data/scenes/{SCENE}/label/frame_00002.json"


@dataclass(frozen=True)
class Case:
    id: str
    stage: str
    rc: int  # 1: bad input data, 2: bad parameters (pipeline/core/errors.py)
    needles: tuple[str, ...]  # what the one stderr line must name (file, field)
    setup: Callable[[Path], None]
    trained: bool = False  # True: a clone of the reference root (query-stage cases); else only the scene
    scene: str = BAD


# ------------------------------------------------------------------------------------------ scene corruptions

def _scene(root: Path) -> Path:
    return root / "data" / "scenes" / BAD


def _truncate(name: str, keep: float) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        p = _scene(root) / "sparse" / "0" / name
        b = p.read_bytes()
        p.write_bytes(b[: int(len(b) * keep)])
    return f


def _text_model_missing_image(root: Path) -> None:
    import pycolmap

    sp = _scene(root) / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(sp))
    for f in sp.iterdir():
        f.unlink()
    rec.write_text(str(sp))
    t = (sp / "images.txt").read_text()
    assert "frame_00003.png" in t
    (sp / "images.txt").write_text(t.replace("frame_00003.png", "frame_00099.png"))


def _gray(root: Path) -> None:
    p = _scene(root) / "images" / "frame_00003.png"
    Image.open(p).convert("L").save(p)


def _gray16(root: Path) -> None:
    p = _scene(root) / "images" / "frame_00003.png"
    a = np.asarray(Image.open(p).convert("L")).astype(np.uint16) * 257
    Image.fromarray(a).save(p)
    assert Image.open(p).mode.startswith("I;16")


def _nan_pose(root: Path) -> None:
    import pycolmap

    sp = _scene(root) / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(sp))
    im = next(im for im in rec.images.values() if im.name == "frame_00003.png")
    fr = rec.frames[im.frame_id]
    fr.rig_from_world = pycolmap.Rigid3d(fr.rig_from_world.rotation, np.array([np.nan, 0.0, np.inf]))
    rec.write(str(sp))
    assert not np.isfinite(pycolmap.Reconstruction(str(sp)).images[im.image_id].cam_from_world().matrix()).all()


def _nan_point(root: Path) -> None:
    import pycolmap

    sp = _scene(root) / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(sp))
    pid = sorted(rec.points3D)[3]
    rec.points3D[pid].xyz = np.array([np.inf, 0.0, np.nan])
    rec.write(str(sp))


def _no_folder(root: Path) -> None:
    shutil.rmtree(_scene(root))


def _param(*path_value) -> Callable[[Path], None]:
    *path, value = path_value

    def f(root: Path) -> None:
        doc = tiny_doc()
        doc["scenes"][BAD] = "tiny"
        d = doc
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
        write_params(root, doc)
    return f


def _label(edit: Callable[[dict], None] | str) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        p = root / LABEL
        if isinstance(edit, str):
            p.write_text(edit)
            return
        d = json.loads(p.read_text())
        edit(d)
        p.write_text(json.dumps(d))
    return f


def _set(path: tuple, value) -> Callable[[dict], None]:
    def f(d: dict) -> None:
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
    return f


CASES = [
    # COLMAP model and images (import)
    Case("truncated_images_bin", "import", 1, ("sparse/0/images.bin", "truncated"), _truncate("images.bin", 0.5)),
    Case("truncated_points3D_bin", "import", 1, ("sparse/0/points3D.bin", "truncated"),
         _truncate("points3D.bin", 0.3)),
    Case("truncated_cameras_bin", "import", 1, ("sparse/0", "camera"), _truncate("cameras.bin", 0.2)),
    Case("text_model_names_missing_image", "import", 1, ("images/frame_00099.png", "missing on disk"),
         _text_model_missing_image),
    Case("grayscale_image", "import", 1, ("images/frame_00003.png", "mode is L"), _gray),
    Case("16bit_image", "import", 1, ("images/frame_00003.png", "16-bit"), _gray16),
    Case("nan_inf_pose", "import", 1, ("sparse/0", "frame_00003.png", "pose is not finite"), _nan_pose),
    Case("nan_inf_point", "import", 1, ("sparse/0", "points3D", "non-finite"), _nan_point),
    Case("scene_listed_without_folder", "import", 1, (f"data/scenes/{BAD}", "scene folder not found"), _no_folder),
    # parameters (exit code 2, before any work)
    Case("param_wrong_type", "stage1", 2, ("params.yaml", "stage1.schedule.iterations", "'many'"),
         _param("stage1", "schedule", "iterations", "many")),
    Case("param_unknown_key", "import", 2, ("params.yaml", "import.holdout", "unknown parameter"),
         _param("import", "holdout", 4)),
    Case("param_wrong_type_in_profile", "import", 2, ("params.yaml", "import.downscale", "'two'"),
         _param("profiles", "tiny", "import", {"downscale": "two"})),
    Case("param_out_of_range", "stage1", 2, ("params.yaml: stage1.schedule.feature_start: ", "iterations"),
         _param("stage1", "schedule", "feature_start", 100)),
    Case("param_seed_outside_base", "stage2", 2, ("params.yaml: stage2.seed: ", "unknown parameter"),
         _param("stage2", "seed", 3)),
    Case("param_bad_device", "import", 2, ("params.yaml: base.device: ", "'gpu'"), _param("base", "device", "gpu")),
    # label JSON (query on a trained scene)
    Case("label_category_number", "query", 1, ("label/frame_00002.json", "objects[2].category"),
         _label(_set(("objects", 2, "category"), 7)), trained=True, scene=SCENE),
    Case("label_bbox_text", "query", 1, ("label/frame_00002.json", "objects[1].bbox"),
         _label(_set(("objects", 1, "bbox"), "wide")), trained=True, scene=SCENE),
    Case("label_not_json", "query", 1, ("label/frame_00002.json", "not valid JSON"), _label("{oops"),
         trained=True, scene=SCENE),
]


@dataclass
class Outcome:
    root: Path
    before: dict[str, str]
    result: subprocess.CompletedProcess


def _artifacts(root: Path) -> dict[str, str]:
    a = root / "data" / "artifacts"
    return hash_tree(a) if a.is_dir() else {}


@pytest.fixture(scope="module")
def outcomes(reference, tmp_path_factory) -> dict[str, Outcome]:
    prepared = {}
    for c in CASES:
        root = tmp_path_factory.mktemp(c.id)
        if c.trained:
            reference.clone(root)
        else:
            doc = tiny_doc()
            doc["scenes"][BAD] = "tiny"
            write_params(root, doc)
            shutil.copytree(reference.root / "data" / "scenes" / SCENE, _scene(root))
        c.setup(root)
        prepared[c.id] = (root, _artifacts(root))
    with ThreadPoolExecutor(max_workers=2) as ex:
        futs = {c.id: ex.submit(cli, prepared[c.id][0], c.stage, c.scene) for c in CASES}
        return {k: Outcome(*prepared[k], f.result()) for k, f in futs.items()}


def one_line_error(r: subprocess.CompletedProcess, rc: int, needles: tuple[str, ...]) -> str:
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == rc, (r.returncode, r.stderr)
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{r.stderr}"
    assert lines[0].startswith("opengaff: error: "), lines[0]
    for n in needles:
        assert n in lines[0], f"{n!r} not in {lines[0]!r}"
    return lines[0]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_and_writes_nothing(outcomes, case):
    o = outcomes[case.id]
    one_line_error(o.result, case.rc, case.needles)
    assert _artifacts(o.root) == o.before, "the artifact folder changed"
    art = o.root / "data" / "artifacts" / case.scene
    assert not art.is_dir() or not leftovers(art)


def test_16bit_rgb_image_is_rejected_or_read_exactly(reference, tmp_path):
    """A 48-bit RGB PNG: either a one-line error, or imported as exactly its high bytes (never garbled)."""
    import cv2

    from pipeline.core.schemas import VIEWS
    from pipeline.core.store import open_store

    root = tmp_path / "root"
    doc = tiny_doc()
    doc["scenes"][BAD] = "tiny"
    write_params(root, doc)
    shutil.copytree(reference.root / "data" / "scenes" / SCENE, _scene(root))
    p = _scene(root) / "images" / "frame_00003.png"
    a8 = np.asarray(Image.open(p).convert("RGB"))
    a16 = a8.astype(np.uint16) * 256 + 255 - a8  # [H, W, 3]: the low byte differs from the high byte
    assert cv2.imwrite(str(p), np.ascontiguousarray(a16[..., ::-1]))
    r = cli(root, "import", BAD)
    if r.returncode != 0:
        one_line_error(r, 1, ("images/frame_00003.png", "16-bit"))
        assert not (root / "data" / "artifacts" / BAD).is_dir() or not _artifacts(root)
    else:
        views = open_store(root / "data" / "artifacts" / BAD / "views.zarr", VIEWS)
        i = views.names("names").index("frame_00003.png")
        np.testing.assert_array_equal(views["images"][i], a8)


# ------------------------------------------------------------------------------------------ warnings, not errors

def test_zero_area_and_out_of_bounds_polygons_warn_and_query_runs(reference, tmp_path):
    root = reference.clone(tmp_path / "root")

    def edit(d: dict) -> None:
        d["objects"][0]["segmentation"] = [[5, 5], [10, 10], [15, 15]]  # collinear: zero area
        d["objects"][1]["segmentation"] = [[60, 40], [90, 40], [90, 70]]  # leaves the 64x48 image
        d["objects"][3]["segmentation"] = [[100, 100], [120, 100], [120, 130]]  # entirely outside

    _label(edit)(root)
    r = ok(cli(root, "query", SCENE))
    warn = [ln for ln in r.stderr.splitlines() if ln.startswith("warning: ") and "frame_00002.json" in ln]
    text = "\n".join(warn)
    assert "objects[0].segmentation: zero-area polygon" in text, r.stderr
    assert "objects[1].segmentation" in text and "leaves the image" in text, r.stderr
    assert "objects[3].segmentation" in text and "outside the image" in text, r.stderr
    assert all(f"{root}/{LABEL}" in ln for ln in warn)  # each warning names the file
    assert snapshot(root)["store:query"] != reference.snap["store:query"]  # the edited GT was used


# ------------------------------------------------------------------------------------------ unsafe categories

def _files(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_category_with_path_traversal_stays_in_output_folder(reference, tmp_path):
    """A label category `../../x` reaches file names only sanitised: query + metrics + ask write nothing outside
    data/artifacts/<scene> (and ask only under its ask/ folder)."""
    outer = tmp_path / "a" / "b"
    root = reference.clone(outer / "root")
    evil = "../../x"
    _label(_set(("objects", 0, "category"), evil))(root)
    before = _files(tmp_path)
    ok(cli(root, "query", SCENE))
    ok(cli(root, "metrics", SCENE))
    art = f"a/b/root/data/artifacts/{SCENE}/"
    after = _files(tmp_path)
    changed = sorted(k for k in after if before.get(k) != after[k])
    assert changed, "query/metrics wrote nothing"
    outside = [k for k in changed if not (k.startswith(art) or k == f"a/b/root/data/metrics/{SCENE}.json")]
    assert not outside, outside
    assert not any(p.name == "x" or p.name.startswith("x.") for p in tmp_path.rglob("*"))

    before = _files(tmp_path)
    r = cli(root, "ask", SCENE, evil)
    after = _files(tmp_path)
    changed = sorted(k for k in after if before.get(k) != after[k])
    outside = [k for k in changed if not k.startswith(art + "ask/")]
    assert not outside, outside
    assert not any(p.name == "x" or p.name.startswith("x.") for p in tmp_path.rglob("*"))
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert changed, "ask wrote nothing"


# ------------------------------------------------------------------------------------------ planted checkpoints

class _Evil:
    """Unpickling this runs `Path(marker).touch()`: what a malicious checkpoint would do."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _plant(path: Path, marker: Path, fmt: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"key": _Evil(marker), "step": 1}
    if fmt == "pickle":
        path.write_bytes(pickle.dumps(payload))
    else:  # a torch.save zip archive whose data.pkl carries the payload
        import torch

        torch.save(payload, path)
    assert not marker.exists()


@pytest.mark.slow
@pytest.mark.parametrize("stage,fname,fmt", [("stage1", "stage1_ckpt.pt", "torch"),
                                             ("stage2", "stage2_s.pt", "pickle")])
def test_planted_pickle_checkpoint_is_never_executed(reference, tmp_path, stage, fname, fmt):
    sanity = tmp_path / "sanity"
    pickle.loads(pickle.dumps(_Evil(sanity)))
    assert sanity.exists()  # a plain unpickle of such a payload really runs it
    root = reference.clone(tmp_path / "root")
    marker = tmp_path / "PWNED"
    _plant(root / "data" / "checkpoints" / SCENE / stage / fname, marker, fmt)
    before = snapshot(root)
    r = cli(root, stage, SCENE)
    assert not marker.exists(), "the planted pickle was executed"
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    if r.returncode == 0:  # ignored, trained from scratch: the same result as an uninterrupted run
        assert snapshot(root)[f"store:{stage}"] == reference.snap[f"store:{stage}"]
    else:  # refused: one line naming the checkpoint, the previous store untouched
        last = [ln for ln in r.stderr.splitlines() if ln.strip()][-1]
        assert last.startswith("opengaff: error: ") and fname in last, r.stderr
        assert r.stderr.count("error") == 1, r.stderr
        assert snapshot(root)[f"store:{stage}"] == before[f"store:{stage}"]
        assert not leftovers(root / "data" / "artifacts" / SCENE)
