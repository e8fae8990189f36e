"""The fault corpus of issue 20: inputs and faults that used to give a silently wrong result, a torn output or a
traceback. Every case is generated here from the tiny reference root (tests/reliability/conftest.py), run through
the real CLI, and must end in the right result or in one line naming the file (exit 1: bad data; 2: parameters and
file-system failures), with the previous outputs untouched.

Cases: stale resume (segment, embed), missing / corrupt / truncated chunks, scene names that escape the root,
a 1-bit oracle mask, a model with zero points or a point at 1e30, non-finite parameters, disk full in a stage-1
checkpoint, an output folder that cannot be created, broken resume files (.npz, stage-2 .pt), parameter errors
without a namespace, YAML errors without a line number, an image whose name is not UTF-8.
"""

from __future__ import annotations

import inspect
import json
import os
import subprocess
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
from PIL import Image

from tests.reliability.conftest import (SCENE, cli, hash_tree, leftovers, ok, output_of, snapshot, start,
                                        synth_entry, tiny_doc, write_params)

KILLED = -9


def _art(root: Path) -> Path:
    return root / "data" / "artifacts" / SCENE


def _scene(root: Path) -> Path:
    return root / "data" / "scenes" / SCENE


def _ckpt(root: Path, stage: str) -> Path:
    return root / "data" / "checkpoints" / SCENE / stage


def one_line(r: subprocess.CompletedProcess, rc: int, *needles: str) -> str:
    """The run failed with exit code `rc`, no traceback, and its last stderr line is its only error line and
    names every needle (progress lines of work done before the failure may precede it)."""
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == rc, (r.returncode, r.stderr[-3000:])
    errors = [ln for ln in lines if "error" in ln.lower()]
    assert lines and errors == lines[-1:], f"expected one error line, last:\n{r.stderr[-3000:]}"
    assert lines[-1].startswith("opengaff: error: "), lines[-1]
    for n in needles:
        assert n.lower() in lines[-1].lower(), f"{n!r} not in {lines[-1]!r}"
    return lines[-1]


def _kill_after_items(root: Path, faulty: Path, stage: str, n: int = 5) -> None:
    p = start(root, stage, SCENE, wrapper=faulty, fault=f"item_save:{n}")
    p.wait(timeout=300)
    out = output_of(p)
    assert p.returncode == KILLED, out[-2000:]
    assert len(list(_ckpt(root, stage).glob("*.npz"))) == n


# ------------------------------------------------------------------------------------------ 1. stale resume

def _erase_one_object(root: Path) -> None:
    """View 0's oracle id map loses its largest object (view 0 is among the checkpointed views)."""
    p = sorted((_scene(root) / "oracle" / "masks").glob("*.png"))[0]
    ids = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert ids.dtype == np.uint16
    vals, counts = np.unique(ids[ids > 0], return_counts=True)
    ids[ids == vals[np.argmax(counts)]] = 0
    cv2.imwrite(str(p), ids)


def _swap_two_names(root: Path) -> None:
    p = _scene(root) / "oracle" / "objects.json"
    d = json.loads(p.read_text())
    objs = d["objects"]
    objs[0]["name"], objs[1]["name"] = objs[1]["name"], objs[0]["name"]
    p.write_text(json.dumps(d))


def case_resume_after_an_input_changed_starts_afresh(reference, faulty, tmp_path, stage, store, change):
    """Killed after 5 of 8 views, then an input the stage reads is changed: the rerun must not mix the 5 stale
    views with fresh ones (it ends with the bytes of a fresh run on the changed input)."""
    root = reference.clone(tmp_path / "root")
    _kill_after_items(root, faulty, stage)
    change(root)
    r = ok(cli(root, stage, SCENE))
    assert "starting afresh" in r.stderr and "resuming" not in r.stderr, r.stderr
    fresh = reference.clone(tmp_path / "fresh")
    change(fresh)
    ok(cli(fresh, stage, SCENE))
    got, want = hash_tree(_art(root) / f"{store}.zarr"), hash_tree(_art(fresh) / f"{store}.zarr")
    assert want != reference.snap[f"store:{store}"]  # the change matters
    assert got == want


# ------------------------------------------------------------------------------------------ 2. chunks

def _chunk(root: Path, store: str, array: str) -> Path:
    files = sorted(p for p in (_art(root) / f"{store}.zarr" / array / "c").rglob("*") if p.is_file())
    assert files, f"{store}.zarr/{array} has no chunk file"
    return files[0]


def _delete(p: Path) -> None:
    p.unlink()


def _scramble(p: Path) -> None:  # same size, other bytes: zstd cannot decode it
    p.write_bytes(np.random.default_rng(0).integers(0, 256, p.stat().st_size, dtype=np.uint8).tobytes())


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


CHUNKS = [("pca", "features", "features", _delete, "missing", "pca"),
          ("segment", "views", "images", _scramble, "corrupt", "masks"),
          ("stage1", "views", "w2c", _truncate, "bytes", "stage1")]


def case_damaged_chunk_is_one_line_naming_store_array_chunk(reference, tmp_path, stage, store, array, damage,
                                                            word, out):
    root = reference.clone(tmp_path / "root")
    damage(_chunk(root, store, array))
    r = cli(root, stage, SCENE)
    one_line(r, 1, f"{store}.zarr", f"array '{array}'", "chunk", word)
    assert snapshot(root)[f"store:{out}"] == reference.snap[f"store:{out}"]  # the good output is not overwritten
    assert not leftovers(_art(root))


# ------------------------------------------------------------------------------------------ 3. scene names

def case_scene_name_in_params_must_be_an_identifier(reference, tmp_path):
    root = reference.clone(tmp_path / "proj" / "root")
    doc = tiny_doc()
    doc["scenes"]["../../escape_scene"] = "tiny"
    write_params(root, doc)
    one_line(cli(root, "import", SCENE), 2, "params.yaml", "scenes", "../../escape_scene", "identifier")


def case_scene_name_argument_must_be_an_identifier(tmp_path):
    root = tmp_path / "proj" / "root"
    doc = tiny_doc()
    doc["synth"]["../../escape_scene"] = synth_entry(0)
    write_params(root, doc)
    one_line(cli(root, "synth", "../../escape_scene", "--profile", "tiny"), 2, "../../escape_scene", "identifier")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["params.yaml", "proj", "root"]  # nothing written


# ------------------------------------------------------------------------------------------ 5. oracle mask depth

def case_one_bit_oracle_mask_is_refused(reference, tmp_path):
    root = reference.clone(tmp_path / "root")
    p = sorted((_scene(root) / "oracle" / "masks").glob("*.png"))[3]
    Image.fromarray(cv2.imread(str(p), cv2.IMREAD_UNCHANGED) > 0).save(p)
    assert Image.open(p).mode == "1"
    one_line(cli(root, "segment", SCENE), 1, str(p.relative_to(root)), "1-bit")
    assert snapshot(root)["store:masks"] == reference.snap["store:masks"]


# ------------------------------------------------------------------------------------------ 6. points

def _edit_points(root: Path, edit) -> None:
    import pycolmap

    sp = _scene(root) / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(sp))
    edit(rec)
    rec.write(str(sp))


def _no_points(rec) -> None:
    for pid in list(rec.points3D):
        rec.delete_point3D(pid)


def _far_point(rec) -> None:
    rec.points3D[sorted(rec.points3D)[3]].xyz = np.array([1e30, 0.0, 0.0])


def case_zero_point_model_is_refused_unless_random_init_is_asked(reference, tmp_path):
    root = reference.clone(tmp_path / "root")
    _edit_points(root, _no_points)
    (_scene(root) / "oracle" / "point_labels.npy").unlink()  # the ground truth of the 400 points it no longer has
    ok(cli(root, "import", SCENE))  # the reader accepts it; stage 1 decides
    one_line(cli(root, "stage1", SCENE), 1, "points_xyz", "no sparse points", "stage1.appearance.random_init_points")
    assert snapshot(root)["store:stage1"] == reference.snap["store:stage1"]


def case_point_at_1e30_is_dropped_with_a_warning(reference, tmp_path):
    root = reference.clone(tmp_path / "root")
    _edit_points(root, _far_point)
    ok(cli(root, "import", SCENE))
    r = ok(cli(root, "stage1", SCENE))
    assert "1 of 400 sparse points lie beyond" in r.stderr and "dropped" in r.stderr, r.stderr[-3000:]
    ply = (_art(root) / "stage1.ply").read_bytes()
    assert b"element vertex" in ply


# ------------------------------------------------------------------------------------------ 7. non-finite floats

def case_non_finite_float_parameter_is_refused(reference, tmp_path, stage, path, value):
    root = reference.clone(tmp_path / "root")
    doc = tiny_doc()
    d = doc
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value
    write_params(root, doc)
    assert ".nan" in (root / "params.yaml").read_text() or ".inf" in (root / "params.yaml").read_text()
    before = snapshot(root)
    one_line(cli(root, stage, SCENE), 2, "params.yaml", f"{path[0] if path[0] != 'profiles' else path[2]}.{path[-1]}",
             "finite")
    assert snapshot(root) == before


# ------------------------------------------------------------------------------------------ 9. disk full

def case_disk_full_in_stage1_checkpoint_is_one_line_and_cleans_up(reference, faulty, tmp_path):
    """The first stage-1 checkpoint's writes hit ENOSPC (/dev/full): one line with the path and the cause, no
    temporary left, the previous store untouched."""
    root = reference.clone(tmp_path / "root")
    p = start(root, "stage1", SCENE, wrapper=faulty, fault="enospc:1")
    p.wait(timeout=300)
    out = output_of(p)
    r = subprocess.CompletedProcess(p.args, p.returncode, "", out)
    one_line(r, 2, "stage1_ckpt.pt", "no space left on device")
    ck = _ckpt(root, "stage1")
    assert not ck.exists() or not [q.name for q in ck.iterdir() if ".tmp" in q.name], list(ck.iterdir())
    assert snapshot(root)["store:stage1"] == reference.snap["store:stage1"]


# ------------------------------------------------------------------------------------------ 10. one line

def case_output_folder_that_cannot_be_made_is_one_line(reference, tmp_path):
    root = reference.clone(tmp_path / "root")
    plots = _art(root) / "plots"
    for q in plots.iterdir():
        q.unlink()
    plots.rmdir()
    plots.write_text("a file where the plots folder belongs\n")
    one_line(cli(root, "codebook", SCENE), 2, str(plots.relative_to(root)), "cannot write")


def case_broken_resume_npz_is_reported_and_redone(reference, faulty, tmp_path):
    root = reference.clone(tmp_path / "root")
    _kill_after_items(root, faulty, "segment")
    bad = _ckpt(root, "segment") / "000002.npz"
    bad.write_bytes(bad.read_bytes()[:100])
    r = ok(cli(root, "segment", SCENE))
    assert "000002.npz: unreadable checkpoint" in r.stderr and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert "(4 views segmented now, 4 from checkpoints)" in r.stderr, r.stderr
    assert snapshot(root)["store:masks"] == reference.snap["store:masks"]


def case_broken_stage2_checkpoint_is_reported_and_retrained(reference, faulty, tmp_path):
    root = reference.clone(tmp_path / "root")
    p = start(root, "stage2", SCENE, wrapper=faulty, fault="stage2_ckpt:1")
    p.wait(timeout=300)
    assert p.returncode == KILLED, output_of(p)[-2000:]
    output_of(p)
    ck = _ckpt(root, "stage2") / "stage2_s.pt"
    ck.write_bytes(ck.read_bytes()[:200])
    r = ok(cli(root, "stage2", SCENE))
    assert "stage2_s.pt: unreadable checkpoint" in r.stderr and "starting fresh" in r.stderr, r.stderr[-3000:]
    assert snapshot(root)["store:stage2"] == reference.snap["store:stage2"]


def case_parameter_errors_name_their_namespace(reference, tmp_path, stage, section, value, needle):
    root = reference.clone(tmp_path / "root")
    doc = tiny_doc()
    doc[section].update(value)
    write_params(root, doc)
    one_line(cli(root, stage, SCENE), 2, f"params.yaml: {needle}: ")
    assert snapshot(root)[f"store:{stage}"] == reference.snap[f"store:{stage}"]


def case_yaml_error_has_a_line_number(tmp_path):
    root = tmp_path / "root"
    write_params(root, tiny_doc())
    text = (root / "params.yaml").read_text().splitlines()
    i = next(k for k, ln in enumerate(text) if ln.startswith("stage1:"))
    text.insert(i + 1, "  iterations: [30, 40")  # an unclosed list inside stage1
    (root / "params.yaml").write_text("\n".join(text) + "\n")
    line = one_line(cli(root, "import", SCENE), 2, "params.yaml", "line ", "not valid YAML")
    assert f"line {i + 2}" in line or f"line {i + 3}" in line, line


def case_image_name_not_utf8_is_one_line(reference, tmp_path):
    """A COLMAP text model naming an image with a byte that is not UTF-8 (the file exists under that name)."""
    import pycolmap

    root = reference.clone(tmp_path / "root")
    sp = _scene(root) / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(sp))
    for f in sp.iterdir():
        f.unlink()
    rec.write_text(str(sp))
    t = (sp / "images.txt").read_bytes()
    assert b"frame_00003.png" in t
    (sp / "images.txt").write_bytes(t.replace(b"frame_00003.png", b"frame_\xff0003.png"))
    img = os.fsencode(_scene(root) / "images")
    os.rename(img + b"/frame_00003.png", img + b"/frame_\xff0003.png")
    before = snapshot(root)["store:views"]
    r = cli(root, "import", SCENE)
    one_line(r, r.returncode if r.returncode in (1, 2) else 2, "frame_\\xff0003.png", "utf-8")
    assert snapshot(root)["store:views"] == before


# ------------------------------------------------------------------------------------------ the run

def _register() -> dict[str, Callable[..., None]]:
    """Case id -> body (a `case_*` function with its parameters bound), the slowest first (two run at a time)."""
    c = {
        "broken_stage2_checkpoint": partial(case_broken_stage2_checkpoint_is_reported_and_retrained),
        "stale_resume_segment_mask_changed": partial(case_resume_after_an_input_changed_starts_afresh,
                                                     stage="segment", store="masks", change=_erase_one_object),
        "broken_resume_npz": partial(case_broken_resume_npz_is_reported_and_redone),
        "disk_full_stage1_checkpoint": partial(case_disk_full_in_stage1_checkpoint_is_one_line_and_cleans_up),
        "point_at_1e30": partial(case_point_at_1e30_is_dropped_with_a_warning),
        "zero_point_model": partial(case_zero_point_model_is_refused_unless_random_init_is_asked),
        "output_folder_not_makeable": partial(case_output_folder_that_cannot_be_made_is_one_line),
        "stale_resume_embed_names_changed": partial(case_resume_after_an_input_changed_starts_afresh,
                                                    stage="embed", store="features", change=_swap_two_names),
    }
    for ch in CHUNKS:
        c[f"chunk_{ch[3].__name__[1:]}_{ch[1]}_{ch[2]}"] = partial(
            case_damaged_chunk_is_one_line_naming_store_array_chunk, stage=ch[0], store=ch[1], array=ch[2],
            damage=ch[3], word=ch[4], out=ch[5])
    c["param_namespace_k_min"] = partial(case_parameter_errors_name_their_namespace, stage="codebook",
                                         section="codebook", value={"k_min": 1}, needle="codebook.k_min")
    c["param_namespace_pca_dim"] = partial(case_parameter_errors_name_their_namespace, stage="pca", section="pca",
                                           value={"dim": 600}, needle="pca.dim")
    c["nan_parameter"] = partial(case_non_finite_float_parameter_is_refused, stage="embed",
                                 path=("embed", "oracle_noise"), value=float("nan"))
    c["inf_parameter_in_profile"] = partial(case_non_finite_float_parameter_is_refused, stage="embed",
                                            path=("profiles", "tiny", "embed", "oracle_noise"), value=float("inf"))
    c["one_bit_oracle_mask"] = partial(case_one_bit_oracle_mask_is_refused)
    c["image_name_not_utf8"] = partial(case_image_name_not_utf8_is_one_line)
    c["yaml_error_line"] = partial(case_yaml_error_has_a_line_number)
    c["scene_name_in_params"] = partial(case_scene_name_in_params_must_be_an_identifier)
    c["scene_name_argument"] = partial(case_scene_name_argument_must_be_an_identifier)
    return c


CASES = _register()


def _call(body: partial, **available) -> None:
    names = inspect.signature(body.func).parameters
    body(**{k: v for k, v in available.items() if k in names and k not in body.keywords})


@pytest.fixture(scope="module")
def corpus(reference, faulty, tmp_path_factory) -> dict[str, BaseException | None]:
    """Every case, two at a time (each runs the CLI in its own clone of the reference root): what it raised."""
    def run(name: str) -> BaseException | None:
        try:
            _call(CASES[name], reference=reference, faulty=faulty, tmp_path=tmp_path_factory.mktemp(name))
        except BaseException as e:  # re-raised by the case's test, with its assertion message
            return e
        return None

    with ThreadPoolExecutor(max_workers=2) as ex:
        return dict(zip(CASES, ex.map(run, CASES)))


@pytest.mark.parametrize("name", list(CASES))
def test_fault_case(corpus, name):
    err = corpus[name]
    if err is not None:
        raise err
