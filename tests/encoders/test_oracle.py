from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from pipeline.encoders.base import LEVELS, segmap
from pipeline.encoders.oracle import OracleImage, OracleSegmenter, OracleText, load_objects, words
from pipeline.errors import InputError


def _scene(tmp_path):
    (tmp_path / "oracle" / "masks").mkdir(parents=True)
    ids = np.zeros((12, 16), np.uint16)
    ids[1:5, 2:9] = 7
    ids[6:11, 10:15] = 300  # > 255: needs the 16-bit PNG
    ids[0, 0] = 3
    cv2.imwrite(str(tmp_path / "oracle" / "masks" / "frame_00001.png"), ids)
    objs = {"objects": [{"id": 3, "name": "blue mug"}, {"id": 7, "name": "red apple"},
                        {"id": 300, "name": "green apple"}]}
    (tmp_path / "oracle" / "objects.json").write_text(json.dumps(objs))
    return ids


def test_segmenter_one_mask_per_id_same_at_every_level(tmp_path):
    ids = _scene(tmp_path)
    vm = OracleSegmenter(tmp_path / "oracle" / "masks").segment(np.zeros((12, 16, 3), np.uint8), "frame_00001")
    assert list(vm.levels) == list(LEVELS)
    lv = vm.levels["s"]
    np.testing.assert_array_equal(lv.object_ids, [3, 7, 300])
    for k, oid in enumerate([3, 7, 300]):
        np.testing.assert_array_equal(lv.masks[k], ids == oid)
    np.testing.assert_array_equal(lv.boxes[1], [2, 1, 6, 3])  # XYWH, SAM convention
    np.testing.assert_array_equal(lv.scores, 1)
    assert all(v is lv for v in vm.levels.values())
    seg = segmap(lv)
    assert seg.dtype == np.int32 and seg[0, 1] == -1 and seg[2, 3] == 1 and seg[7, 11] == 2
    half = OracleSegmenter(tmp_path / "oracle" / "masks").segment(np.zeros((6, 8, 3), np.uint8), "frame_00001")
    assert half.levels["default"].masks.shape[1:] == (6, 8)  # nearest-resized to the image


def test_segmenter_missing_or_broken_png(tmp_path):
    _scene(tmp_path)
    seg = OracleSegmenter(tmp_path / "oracle" / "masks")
    with pytest.raises(InputError, match="frame_00002.png"):
        seg.segment(np.zeros((12, 16, 3), np.uint8), "frame_00002")
    (tmp_path / "oracle" / "masks" / "frame_00003.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="frame_00003.png"):
        seg.segment(np.zeros((12, 16, 3), np.uint8), "frame_00003")
    with pytest.raises(InputError, match="aspect"):
        seg.segment(np.zeros((12, 40, 3), np.uint8), "frame_00001")
    with pytest.raises(InputError, match="objects.json"):
        load_objects(tmp_path / "nope" / "objects.json")


def test_text_is_compositional():
    t = OracleText(dim=512, seed=0)
    e = t.encode_text(["red apple", "green apple", "blue mug", "Red  APPLE!"])
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1, atol=1e-6)
    assert e[0] @ e[1] > 0.35 and abs(e[0] @ e[2]) < 0.2  # share "apple" (cos ~0.5) vs unrelated (~0)
    np.testing.assert_array_equal(e[0], e[3])  # case and punctuation do not matter
    assert words("dall-e brand") == ["dall", "e", "brand"]
    assert np.isfinite(t.encode_text([" "])).all()
    assert not np.allclose(OracleText(512, seed=1).encode_text(["red apple"]), e[0])


def test_text_values_are_fixed_for_a_seed():
    t = OracleText(dim=512, seed=0)
    np.testing.assert_allclose(t.encode_text(["red apple"])[0, :4], [0.02189985, -0.00911378, -0.00929108, -0.01522158],
                               atol=1e-7)
    np.testing.assert_allclose(t.word_vector("apple")[:3], [0.0223948, -0.01901268, -0.05545685], atol=1e-7)
    np.testing.assert_allclose(OracleText(16, 3).encode_text(["Blue mug!"])[0, :3], [-0.52290744, -0.25066376,
                                                                                   -0.06823922], atol=1e-7)
    code = ("from pipeline.encoders.oracle import OracleText; import numpy as np; "
            "print(OracleText(512, 0).encode_text(['red apple'])[0, :4].tolist())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONHASHSEED": "123", "PATH": "/usr/bin:/bin"}, cwd=str(__import__("pathlib").Path(
                             __file__).resolve().parents[2]))
    np.testing.assert_allclose(json.loads(out.stdout), t.encode_text(["red apple"])[0, :4], atol=0)


def test_image_embedder_names_and_view_noise(tmp_path):
    _scene(tmp_path)
    lv = OracleSegmenter(tmp_path / "oracle" / "masks").segment(np.zeros((12, 16, 3), np.uint8),
                                                                "frame_00001").levels["m"]
    text = OracleText(dim=64, seed=0)
    clean = OracleImage(tmp_path / "oracle" / "objects.json", text=text)
    f = clean.embed_masks(np.zeros((12, 16, 3), np.uint8), lv, view_index=0)
    np.testing.assert_allclose(f, text.encode_text(["blue mug", "red apple", "green apple"]), atol=1e-6)
    noisy = OracleImage(tmp_path / "oracle" / "objects.json", text=text, noise_std=0.3, seed=5)
    a = noisy.embed_masks(None, lv, view_index=0)
    b = noisy.embed_masks(None, lv, view_index=1)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1, atol=1e-6)
    np.testing.assert_array_equal(a, noisy.embed_masks(None, lv, view_index=0))  # deterministic
    assert not np.allclose(a, b)
    assert ((a * f).sum(1) > 0.85).all()  # still close to the clean name embedding
    with pytest.raises(InputError, match="object id 9"):
        clean.embed_objects(np.array([9]), 0)


def test_image_embedder_repeated_ids_get_their_own_rows(tmp_path):
    """Each distinct id is computed once per call: repeated and reordered ids give the rows of one-id calls."""
    _scene(tmp_path)
    noisy = OracleImage(tmp_path / "oracle" / "objects.json", text=OracleText(dim=32), noise_std=0.3, seed=2)
    ids = np.array([300, 3, 300, 7, 3], np.int32)
    f = noisy.embed_objects(ids, 4)  # [5, 32]
    np.testing.assert_array_equal(f, np.concatenate([noisy.embed_objects(np.array([i]), 4) for i in ids]))
    assert f.dtype == np.float32 and noisy.embed_objects(np.zeros(0, np.int32), 4).shape == (0, 32)
