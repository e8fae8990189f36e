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


def test_a_new_backend_is_one_registry_entry(tmp_path, monkeypatch):
    """A segment/embed backend added to its registry is built, keyed and pre-flight checked through its entry alone
    (make, inputs, check), and the oracle/SAM/CLIP entries keep their own checks."""
    from pipeline.preprocess import embedding, segmentation
    from pipeline.preprocess.embedding import EmbedBackend, embedder_inputs, make_mask_embedder, make_text_encoder
    from pipeline.preprocess.segmentation import SegmentBackend, make_segmenter, segmenter_inputs

    made = []

    def check_seg(cfg, scene_dir, names):
        assert names is not None and len(names) == 4  # a LERF layout: the views are known before import
        return f"toy masks for {len(names)} views"

    monkeypatch.setitem(segmentation.SEGMENT_BACKENDS, "toy", SegmentBackend(
        lambda cfg, d, dev: made.append(("seg", d, dev)) or "segmenter", lambda cfg, d: [d / "toy"], check_seg))
    monkeypatch.setitem(embedding.EMBED_BACKENDS, "toy", EmbedBackend(
        lambda cfg, seed, dev: ("text", seed), lambda cfg, d, seed, dev: ("masks", seed), lambda cfg, d: [],
        lambda cfg, d: "toy features"))
    seg, emb = SegmentConfig(backend="toy"), EmbedConfig(backend="toy")
    make_scene(tmp_path / "s")
    assert make_segmenter(seg, tmp_path / "s", "cpu") == "segmenter" and made == [("seg", tmp_path / "s", "cpu")]
    assert segmenter_inputs(seg, tmp_path / "s") == [tmp_path / "s" / "toy"]
    assert make_text_encoder(emb, 3, "cpu") == ("text", 3) and make_mask_embedder(emb, tmp_path, 4, "cpu") == (
        "masks", 4)
    assert embedder_inputs(emb, tmp_path) == []
    lines = _lines(preflight(tmp_path / "s", ImportConfig(), seg, emb))
    assert lines["masks"] == "ok   masks: toy masks for 4 views" and lines["features"] == "ok   features: toy features"
    # the built-in entries: what each reads, and what the query stage may score
    assert segmenter_inputs(SegmentConfig(backend="oracle"), tmp_path) == [tmp_path / "oracle" / "masks"]
    assert embedder_inputs(EmbedConfig(backend="oracle"), tmp_path) == [tmp_path / "oracle" / "objects.json"]
    assert segmenter_inputs(SegmentConfig(), tmp_path) == [] == embedder_inputs(EmbedConfig(), tmp_path)
    assert [n for n, b in segmentation.SEGMENT_BACKENDS.items() if b.object_ids] == ["oracle"]
    assert [n for n, b in embedding.EMBED_BACKENDS.items() if b.ceiling] == ["oracle"]


def test_scannet_layout_checks_the_oracle_masks_folder(tmp_path):
    """A ScanNet layout lists its views only at import: the oracle segment check looks for the folder."""
    from pipeline.synth import SynthConfig, write_scene

    write_scene(tmp_path / "s", SynthConfig(kind="scannet", objects="room", n_views=2, width=32, height=24,
                                            n_points=50, seed=1))
    lines = _lines(preflight(tmp_path / "s", ImportConfig(), *ORACLE))
    assert lines["masks"] == f"ok   masks: segment.backend oracle: {tmp_path / 's' / 'oracle' / 'masks'}"
    assert lines["features"].startswith("ok   features: embed.backend oracle: ")
    import shutil

    shutil.rmtree(tmp_path / "s" / "oracle" / "masks")
    lines = _lines(preflight(tmp_path / "s", ImportConfig(), *ORACLE))
    assert lines["masks"] == f"FAIL masks: {tmp_path / 's' / 'oracle' / 'masks'}: not found (segment.backend: oracle)"
