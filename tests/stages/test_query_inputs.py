"""Bad label input is reported by file name and the rest of the evaluation still runs."""

from __future__ import annotations

import json

import pytest

from pipeline.core.errors import InputError
from pipeline.query.answer import match_frames


def _label(path, name, objects, w=40, h=30):
    path.write_text(json.dumps({"info": {"name": name, "width": w, "height": h}, "objects": objects}))


def _obj(cat, poly):
    xs, ys = [p[0] for p in poly], [p[1] for p in poly]
    return {"category": cat, "bbox": [min(xs), min(ys), max(xs), max(ys)], "segmentation": poly}


def test_unknown_frame_missing_category_and_out_of_bounds(tmp_path, capsys):
    d = tmp_path / "label"
    d.mkdir()
    _label(d / "frame_00001.json", "frame_00001.jpg", [_obj("red apple", [[2, 2], [10, 2], [10, 9]]),
                                                       _obj("purple giraffe", [[20, 20], [30, 20], [30, 28]])])
    _label(d / "frame_00002.json", "frame_00002.jpg", [_obj("red apple", [[30, 20], [60, 20], [60, 40]])])
    _label(d / "frame_00099.json", "frame_00099.jpg", [_obj("red apple", [[2, 2], [10, 2], [10, 9]])])
    names = ["frame_00001.png", "frame_00002.png", "frame_00003.png"]
    frames = match_frames(d, names, known={"red apple", "green apple"})
    err = capsys.readouterr().err
    assert [f.view for f in frames] == [0, 1]  # frame 99 skipped, the others evaluated
    assert "frame_00099.json: frame 'frame_00099' is not among the imported views; skipped" in err
    assert "frame_00001.json: category 'purple giraffe' is not an object of the scene" in err
    assert "frame_00002.json: objects[0].segmentation" in err and "leaves the image, clipped" in err
    assert frames[1].labels.categories[0].mask[20:, 30:].sum() > 0  # clipped, still used


def test_wrong_types_are_an_error_naming_file_and_field(tmp_path):
    d = tmp_path / "label"
    d.mkdir()
    (d / "frame_00001.json").write_text(json.dumps({"info": {"name": "frame_00001.jpg", "width": 40, "height": 30},
                                                    "objects": [{"category": 3, "bbox": [0, 0, 1, 1],
                                                                 "segmentation": [[0, 0], [1, 0], [1, 1]]}]}))
    with pytest.raises(InputError, match=r"frame_00001\.json.*objects\[0\]\.category"):
        match_frames(d, ["frame_00001.png"])


def test_label_one_pixel_off_is_accepted_a_real_aspect_mismatch_refused(tmp_path, capsys):
    """issue 16 item 3 (988x730 labels on 988x731 frames) and issue 20 item 5 (320x120 on 160x120 views)."""
    d = tmp_path / "label"
    d.mkdir()
    poly = [[2, 2], [10, 2], [10, 9]]
    _label(d / "frame_00001.json", "frame_00001.jpg", [_obj("cup", poly)], w=988, h=730)
    frames = match_frames(d, ["frame_00001.jpg"], view_hw=(731, 988))
    assert len(frames) == 1 and "1-pixel rounding" in capsys.readouterr().err
    # labels at the native size of views imported with downscale 2 (731 // 2 = 365): rounding, accepted
    assert len(match_frames(d, ["frame_00001.jpg"], view_hw=(365, 494))) == 1
    _label(d / "frame_00001.json", "frame_00001.jpg", [_obj("cup", poly)], w=988, h=731)
    assert len(match_frames(d, ["frame_00001.jpg"], view_hw=(731, 988))) == 1
    assert "rounding" not in capsys.readouterr().err  # the exact size: no warning
    _label(d / "frame_00001.json", "frame_00001.jpg", [_obj("cup", poly)], w=320, h=120)
    with pytest.raises(InputError, match=r"frame_00001\.json: info\.width/info\.height: the label is 320x120 but "
                                         r"the views are 160x120, a different aspect ratio"):
        match_frames(d, ["frame_00001.jpg"], view_hw=(120, 160))
    _label(d / "frame_00001.json", "frame_00001.jpg", [_obj("cup", poly)], w=988, h=728)  # 3 px: not rounding
    with pytest.raises(InputError, match="different aspect ratio"):
        match_frames(d, ["frame_00001.jpg"], view_hw=(731, 988))


def test_labels_of_views_in_sub_folders(tmp_path, capsys):
    d = tmp_path / "label"
    d.mkdir()
    poly = [[2, 2], [10, 2], [10, 9]]
    _label(d / "a.json", "cam1/0001.jpg", [_obj("cup", poly)])
    _label(d / "b.json", "0002.jpg", [_obj("cup", poly)])
    _label(d / "c.json", "0001.jpg", [_obj("cup", poly)])  # two views have this stem: ambiguous, reported
    frames = match_frames(d, ["cam0/0001.jpg", "cam0/0002.jpg", "cam1/0001.jpg"], view_hw=(30, 40))
    assert [f.view for f in frames] == [2, 1]
    assert "c.json: frame '0001' is not among the imported views" in capsys.readouterr().err
