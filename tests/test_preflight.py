"""Pre-flight (`opengaff check`, issue 16 item 4): every problem of a user's scene, one line each, before any stage."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from pipeline.cli import main
from pipeline.preprocess.embedding import EmbedConfig
from pipeline.preprocess.encoders.sam import SamSettings
from pipeline.preprocess.segmentation import SegmentConfig
from pipeline.scene.lerf import ImportConfig
from pipeline.scene.preflight import preflight
from tests.test_scene_import import make_scene
from tests.test_undistort import make_distorted_scene

ORACLE = (SegmentConfig(backend="oracle"), EmbedConfig(backend="oracle"))


def _label(path: Path, name: str, w: int = 40, h: int = 30) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"info": {"name": name, "width": w, "height": h}, "objects": [
        {"category": "cup", "bbox": [1, 1, 5, 5], "segmentation": [[1, 1], [5, 1], [5, 5]]}]}))


def _oracle(root: Path, names: list[str]) -> None:
    (root / "oracle" / "masks").mkdir(parents=True)
    for n in names:
        Image.fromarray(np.ones((30, 40), np.uint16)).save(root / "oracle" / "masks" / f"{Path(n).stem}.png")
    (root / "oracle" / "objects.json").write_text(json.dumps({"objects": [{"id": 1, "name": "cup"}]}))


def _lines(checks) -> dict[str, str]:
    return {c.name: str(c) for c in checks}


def test_good_scene_with_oracle_backends(tmp_path):
    gt = make_scene(tmp_path / "s")
    _oracle(tmp_path / "s", gt["names"])
    _label(tmp_path / "s" / "label" / "frame_00002.json", "frame_00002.png")
    _label(tmp_path / "s" / "label" / "extra.json", "not_a_view.png")
    lines = _lines(preflight(tmp_path / "s", ImportConfig(), *ORACLE))
    assert all(line.startswith("ok") for line in lines.values()), lines
    assert lines["cameras"].endswith("4 images, 1 camera(s) PINHOLE")
    assert "1 of 2 label files name imported views (1 frame-category pairs); 1 skipped" in lines["labels"]


def test_every_problem_is_one_line(tmp_path):
    make_scene(tmp_path / "s")
    _label(tmp_path / "s" / "label" / "frame_00001.json", "frame_00001.png", w=80, h=30)  # wrong aspect
    seg = SegmentConfig(sam=SamSettings(checkpoint=str(tmp_path / "sam.pth")))  # absent
    emb = EmbedConfig(pretrained=str(tmp_path / "clip.safetensors"))
    checks = preflight(tmp_path / "s", ImportConfig(), seg, emb)
    lines = _lines(checks)
    assert [c.ok for c in checks] == [True, True, False, False, False], lines
    assert "frame_00001.json: info.width/info.height: the label is 80x30" in lines["labels"]
    assert lines["masks"].startswith(f"FAIL masks: SAM checkpoint {tmp_path / 'sam.pth'} not found: place "
                                     "sam_vit_h_4b8939.pth")
    assert "clip.safetensors not found" in lines["features"]
    assert all("\n" not in line for line in lines.values())


def test_distorted_cameras_with_labels_fail_before_import(tmp_path):
    make_distorted_scene(tmp_path / "s", n=2)
    lines = _lines(preflight(tmp_path / "s", ImportConfig(), *ORACLE))
    assert "distorted: import undistorts them with pycolmap" in lines["cameras"]
    _label(tmp_path / "s" / "label" / "view_0.json", "view_0.png", 96, 72)
    lines = _lines(preflight(tmp_path / "s", ImportConfig(), *ORACLE))
    assert lines["cameras"].startswith("FAIL cameras:") and "the scene has labels" in lines["cameras"]


def test_cli_check_writes_the_report_or_fails_with_one_line(tmp_path, capsys):
    root = tmp_path / "proj"
    gt = make_scene(root / "data" / "scenes" / "mine")
    params = yaml.safe_load((Path(__file__).resolve().parents[1] / "params.yaml").read_text())
    params["scenes"] = {"mine": "own_oracle"}
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    argv = ["check", "mine", "--root", str(root), "--params", str(root / "params.yaml")]
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 1
    err = capsys.readouterr().err
    assert "FAIL masks:" in err and "oracle mask missing" in err
    assert err.strip().splitlines()[-1].startswith("opengaff: error: pre-flight: 2 of 5 checks failed")
    assert not (root / "data" / "artifacts" / "mine" / "check.json").exists()
    _oracle(root / "data" / "scenes" / "mine", gt["names"])
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 0
    doc = json.loads((root / "data" / "artifacts" / "mine" / "check.json").read_text())
    assert doc["profile"] == "own_oracle" and [c["name"] for c in doc["checks"]] == [
        "layout", "cameras", "labels", "masks", "features"]
    assert str(root) not in json.dumps(doc)  # no machine-specific paths in a DVC output
