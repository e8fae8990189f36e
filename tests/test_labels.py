"""pipeline.scene.labels: LERF-OVS label parsing, LangSplat-identical rasterisation, errors, warnings, safe names."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.core.errors import InputError
from pipeline.scene.labels import (
    load_frame_labels,
    load_label_dir,
    parse_frame_labels,
    rasterize_polygon,
    sanitize_category,
)

SRC = "label/frame_00002.json"


def _frame(objects: list, width: object = 20, height: object = 10, name: str = "frame_00002.jpg") -> dict:
    return {"info": {"name": name, "width": width, "height": height}, "objects": objects}


def _square(x0: float, y0: float, x1: float, y1: float) -> list:
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def _obj(cat: object, seg: object, bbox: object = (0, 0, 1, 1)) -> dict:
    return {"category": cat, "segmentation": seg, "bbox": list(bbox) if isinstance(bbox, tuple) else bbox}


def test_square_polygon_fills_edges_inclusive():
    fr, warns = parse_frame_labels(_frame([_obj("cup", _square(2, 2, 6, 6), (2, 2, 6, 6))]), SRC)
    assert warns == []
    assert (fr.frame_name, fr.stem, fr.width, fr.height, fr.source) == ("frame_00002.jpg", "frame_00002", 20, 10, SRC)
    m = fr.get("cup").mask
    assert m.shape == (10, 20) and m.dtype == bool
    assert m.sum() == 25 and m[2:7, 2:7].all()  # corners (2,2)-(6,6) -> 5x5 pixels


def test_same_category_polygons_merge_and_boxes_stack():
    objs = [_obj("cup", _square(1, 1, 3, 3), (1, 1, 3, 3)),
            _obj("plate", _square(10, 1, 12, 2), (10, 1, 12, 2)),
            _obj("cup", _square(14, 5, 16, 8), [[16, 8], [14, 5]])]  # nested, reversed corners
    fr, _ = parse_frame_labels(_frame(objs), SRC)
    assert fr.category_names == ["cup", "plate"]  # first-appearance order
    cup = fr.get("cup")
    assert cup.mask.sum() == 9 + 12
    assert cup.mask[1:4, 1:4].all() and cup.mask[5:9, 14:17].all()
    np.testing.assert_array_equal(cup.boxes, [[1, 1, 3, 3], [14, 5, 16, 8]])  # min/max applied
    assert fr.get("plate").boxes.shape == (1, 4)


def test_points_truncate_like_int32_cast_and_match_langsplat():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-3, 23, size=(7, 2)).round(2).tolist()
    fr, _ = parse_frame_labels(_frame([_obj("x", pts)]), SRC)
    # LangSplat eval/utils.py polygon_to_mask
    ref = np.zeros((10, 20), dtype=np.uint8)
    cv2.fillPoly(ref, [np.asarray(pts, dtype=np.int32)], 1)
    np.testing.assert_array_equal(fr.get("x").mask, ref.astype(bool))
    # 2.9 truncates to 2, not rounded to 3
    assert rasterize_polygon(np.asarray([[2.9, 2.9], [5.9, 2.9], [5.9, 5.9]], dtype=np.int32), 10, 20)[2, 2]


@pytest.mark.parametrize("objs, field", [
    ([_obj("a", _square(1, 1, 3, 3)), _obj(7, _square(1, 1, 3, 3))], "objects[1].category"),
    ([_obj("a", _square(1, 1, 3, 3))] * 3 + [_obj("b", [[1, 2], [3]])], "objects[3].segmentation"),
    ([_obj("a", [[1, "2"], [3, 4], [5, 6]])], "objects[0].segmentation"),
    ([_obj("a", "1,2,3,4")], "objects[0].segmentation"),
    ([_obj("a", [[[1, 2], [3, 4], [5, 6]]])], "objects[0].segmentation"),
    ([_obj("a", _square(1, 1, 3, 3), (1, 2, 3))], "objects[0].bbox"),
    ([_obj("a", _square(1, 1, 3, 3), [[1, 2], [3, "4"]])], "objects[0].bbox"),
    ([{"category": "a", "segmentation": _square(1, 1, 3, 3)}], "objects[0].bbox"),
    ([_obj("a", [[1, float("nan")], [3, 4], [5, 6]])], "objects[0].segmentation"),
])
def test_type_errors_name_file_and_field(objs, field):
    with pytest.raises(InputError) as e:
        parse_frame_labels(_frame(objs), SRC)
    msg = str(e.value)
    assert msg.startswith(f"{SRC}: {field}:") and "\n" not in msg


def test_segmentation_error_message_is_exact():
    objs = [_obj("a", _square(1, 1, 3, 3))] * 3 + [_obj("b", [1, 2, 3, 4])]
    with pytest.raises(InputError, match=r"^label/frame_00002\.json: objects\[3\]\.segmentation: expected a list "
                                         r"of \[x, y\] pairs$"):
        parse_frame_labels(_frame(objs), SRC)


@pytest.mark.parametrize("width, height, field", [(988.0, 730, "info.width"), ("988", 730, "info.width"),
                                                  (True, 730, "info.width"), (988, None, "info.height"),
                                                  (0, 730, "info.width")])
def test_info_errors(width, height, field):
    with pytest.raises(InputError, match=f"^{SRC}: {field}:"):
        parse_frame_labels(_frame([], width=width, height=height), SRC)
    with pytest.raises(InputError, match="objects"):
        parse_frame_labels({"info": {"name": "f.jpg", "width": 4, "height": 4}}, SRC)


def test_zero_area_polygon_warns_and_is_skipped():
    objs = [_obj("cup", [[1, 1], [5, 1], [8, 1]]),            # collinear: cv2 would draw a line
            _obj("cup", _square(10, 2, 12, 4)),
            _obj("cup", [[1.2, 7.1], [1.9, 8.5]])]            # 2 points
    fr, warns = parse_frame_labels(_frame(objs), SRC)
    assert fr.get("cup").mask.sum() == 9                       # only the square
    assert len(fr.get("cup").boxes) == 3                       # boxes are still used for localization
    texts = [str(w) for w in warns]
    assert any(t.startswith(f"{SRC}: objects[0].segmentation:") and "zero-area" in t for t in texts)
    assert any(t.startswith(f"{SRC}: objects[2].segmentation:") and "zero-area" in t for t in texts)


def test_out_of_bounds_polygon_is_clipped_or_skipped_with_warning():
    objs = [_obj("a", _square(15, 5, 30, 20)), _obj("b", _square(-9, -9, -2, -3)), _obj("c", _square(1, 1, 2, 2))]
    fr, warns = parse_frame_labels(_frame(objs), SRC)
    a = fr.get("a").mask
    assert a.sum() == 5 * 5 and a[5:10, 15:20].all()           # clipped to the 20x10 canvas
    assert fr.get("b").mask.sum() == 0                          # entirely outside
    assert fr.get("c").mask.sum() == 4                          # the rest is untouched
    by_field = {w.field: w.message for w in warns if w.field.endswith("segmentation")}
    assert "clipped" in by_field["objects[0].segmentation"]
    assert "skipped" in by_field["objects[1].segmentation"]
    assert "objects[2].segmentation" not in by_field
    assert any("'b'" in str(w) and "empty mask" in str(w) for w in warns)


def test_load_frame_and_dir(tmp_path: Path):
    d = tmp_path / "label"
    d.mkdir()
    for n in (41, 2, 105):
        (d / f"frame_{n:05d}.json").write_text(json.dumps(_frame([_obj("x", _square(1, 1, 2, 2))],
                                                                 name=f"frame_{n:05d}.jpg")))
    frames, warns = load_label_dir(d, log_warnings=False)
    assert [f.stem for f in frames] == ["frame_00002", "frame_00041", "frame_00105"]
    assert warns == []
    (d / "notes.json").write_text("{}")  # a JSON that is no label file is named, never skipped silently
    with pytest.raises(InputError, match=r"notes\.json: info: expected an object"):
        load_label_dir(d)
    (d / "notes.json").unlink()
    (d / "frame_00007.json").write_text("{not json")
    with pytest.raises(InputError, match=r"frame_00007\.json: <root>: not valid JSON"):
        load_label_dir(d)
    with pytest.raises(InputError, match="cannot read"):
        load_frame_labels(d / "missing.json")
    fr, warns = load_frame_labels(d / "frame_00041.json")
    assert fr.source.endswith("frame_00041.json")


def test_name_mismatch_warns():
    _, warns = parse_frame_labels(_frame([], name="frame_00003.jpg"), SRC)
    assert [w.field for w in warns] == ["info.name"]


def test_sanitize_category_stays_inside_folder(tmp_path: Path):
    for bad in ["../../x", "..", ".", "/etc/passwd", "a/../../b", "", "...hidden", "x\x00y", "C:\\win"]:
        s = sanitize_category(bad)
        assert s and not s.startswith(".") and all(c.isascii() and (c.isalnum() or c in "._-") for c in s)
        p = (tmp_path / s).resolve()
        assert p.parent == tmp_path.resolve(), (bad, s)


def test_sanitize_category_is_stable_bounded_and_collision_free():
    assert sanitize_category("cup") == "cup"
    assert sanitize_category("red apple") == sanitize_category("red apple")
    assert sanitize_category("red apple").startswith("red_apple-")
    names = ["a b", "a_b", "a/b", "a.b", "A b", "a B", "Cup", "cup", "x" * 200, "x" * 199 + "y", "../../x", "_.._x"]
    outs = [sanitize_category(n) for n in names]
    assert len(set(outs)) == len(names)
    assert len({o.lower() for o in outs}) == len(names)  # also apart on case-insensitive file systems
    assert max(len(o) for o in outs) <= 64 + 9


def test_every_json_under_label_is_read_whatever_its_name(tmp_path: Path):
    """issue 16: files not named frame_*.json (and ones in sub-folders) used to be skipped without a word."""
    d = tmp_path / "label"
    (d / "kitchen").mkdir(parents=True)
    for rel, name in [("frame_00001.json", "frame_00001.jpg"), ("IMG 0042.json", "IMG 0042.jpg"),
                      ("kitchen/cam0_0007.json", "cam0_0007.jpg"), ("café.json", "café.png")]:
        (d / rel).write_text(json.dumps(_frame([_obj("x", _square(1, 1, 2, 2))], name=name)), encoding="utf-8")
    (d / "frame_00001.jpg").write_bytes(b"not read")  # LERF-OVS keeps a jpg beside each json
    frames, warns = load_label_dir(d, log_warnings=False)
    assert sorted(f.stem for f in frames) == ["IMG 0042", "café", "cam0_0007", "frame_00001"]
    assert warns == []


def test_lerf_ovs_extra_keys_are_ignored():
    obj = _obj("cup", _square(2, 2, 6, 6), (2, 2, 6, 6))
    obj.update(group=None, depth=3.5, note="occluded", flags={}, shape_type="polygon")
    data = _frame([obj])
    data.update(version="5.0.1", imageData=None)
    fr, warns = parse_frame_labels(data, SRC)
    assert warns == [] and fr.get("cup").mask.sum() == 25


def test_lerf_ovs_float_polygons_and_nested_bbox():
    pts = [[2.7, 2.2], [6.9, 2.4], [6.5, 6.99], [2.01, 6.5]]  # LERF-OVS polygons are float [[x, y], ...]
    fr, _ = parse_frame_labels(_frame([_obj("cup", pts, [[2.7, 2.2], [6.9, 6.99]])]), SRC)
    ref = np.zeros((10, 20), np.uint8)
    cv2.fillPoly(ref, [np.asarray(pts, np.int32)], 1)  # truncated, as LangSplat's polygon_to_mask
    np.testing.assert_array_equal(fr.get("cup").mask, ref.astype(bool))
    np.testing.assert_allclose(fr.get("cup").boxes, [[2.7, 2.2, 6.9, 6.99]])
