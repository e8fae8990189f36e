from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from pipeline.core.errors import InputError
from pipeline.preprocess.encoders.base import LEVELS, segmap
from pipeline.preprocess.encoders.oracle import OracleImage, OracleSegmenter, OracleText, load_objects, words
from pipeline.query.relevancy import NEGATIVES, relevancy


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


ABSENT = ["piano", "umbrella", "giraffe", "laptop", "bicycle", "teapot", "spaceship", "red car", "green sofa",
          "blue whale", "wooden spoon", "stack of pancakes"]  # no shared word, or a shared modifier only


def test_clip_like_cosine_statistics():
    """The statistics the oracle imitates (OracleStats): own > shared head noun > shared modifier > unrelated,
    and the canonical negatives sit between a shared head noun and a shared modifier, close to every image."""
    t = OracleText(dim=512, seed=0)
    s = t.stats
    img = t.encode_image_names(["red apple", "green apple", "stack of books", "white plate"])
    txt = t.encode_text(["red apple", "green apple", "red mug", "piano", *NEGATIVES])
    np.testing.assert_allclose(np.linalg.norm(img, axis=1), 1, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(txt, axis=1), 1, atol=1e-6)
    c = img @ txt.T
    tol = 0.03  # random word-vector overlaps in 512-D: ~N(0, 1/512) times the semantic coefficients
    assert abs(c[0, 0] - s.own) < tol and abs(c[1, 1] - s.own) < tol
    assert abs(c[0, 1] - s.cos(s.head_weight)) < tol  # shares the head noun "apple"
    assert abs(c[0, 2] - s.cos(s.modifier_weight)) < tol  # shares the modifier "red"
    assert abs(c[0, 3] - s.unrelated) < tol
    assert np.all(np.abs(c[:, 4:] - s.negative) < tol)  # generic words: close to every image
    assert c[0, 0] > c[0, 1] > c[0, 2] > c[0, 3]
    assert (img @ img.T).min() > 0.6 and (txt @ txt.T).min() > 0.6  # CLIP's modality gap: high within a modality
    assert np.isfinite(t.encode_text([" "])).all()
    assert words("dall-e brand") == ["dall", "e", "brand"]
    np.testing.assert_array_equal(t.encode_text(["red apple"]), t.encode_text(["Red  APPLE!"]))


def test_relevancy_orders_exact_partial_unrelated_and_absent_is_no_match():
    """Under the LERF relevancy (temperature 10): an exact match beats a partial word match, which beats an
    unrelated phrase; a phrase naming nothing in the scene stays below 0.5 (prefers a negative) on every object."""
    t = OracleText(dim=512, seed=0)
    scene = ["red apple", "green apple", "yellow banana", "blue mug", "red mug", "white plate", "stack of books",
             "green toy chair", "wooden table", "tiled floor"]
    img = torch.as_tensor(t.encode_image_names(scene))
    neg = torch.as_tensor(t.encode_text(list(NEGATIVES)))
    r = relevancy(img, torch.as_tensor(t.encode_text(scene)), neg)  # [objects, queries]
    own = r.diagonal()
    assert (own > 0.65).all()
    off = r.masked_fill(torch.eye(len(scene), dtype=torch.bool), 0)
    assert (own > off.max(dim=0).values + 0.15).all()  # every query's own object wins by a margin
    ra = relevancy(img, torch.as_tensor(t.encode_text(["green apple", "red mug", "piano"])), neg)[0]  # red apple
    assert r[0, 0] > ra[0] > ra[1] > ra[2]  # exact > shared head noun > shared modifier > unrelated
    absent = relevancy(img, torch.as_tensor(t.encode_text(ABSENT)), neg)
    assert absent.max() < 0.5
    nothing = torch.as_tensor(t.encode_image_names([None]))
    assert relevancy(nothing, torch.as_tensor(t.encode_text(scene)), neg).max() < 0.4


def test_text_values_are_fixed_for_a_seed():
    t = OracleText(dim=512, seed=0)
    np.testing.assert_allclose(t.encode_text(["red apple"])[0, :4], [-0.04219776, -0.081759, 0.02845384, -0.04681348],
                               atol=1e-7)
    np.testing.assert_allclose(t.word_vector("apple")[:3], [0.01468103, -0.02930811, -0.05298201], atol=1e-7)
    np.testing.assert_allclose(OracleText(16, 3).encode_text(["Blue mug!"])[0, :3], [-0.15728484, -0.52232921,
                                                                                   -0.10467332], atol=1e-7)
    assert not np.allclose(OracleText(512, seed=1).encode_text(["red apple"]), t.encode_text(["red apple"]))
    code = ("from pipeline.preprocess.encoders.oracle import OracleText; import numpy as np; "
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
    np.testing.assert_allclose(f, text.encode_image_names(["blue mug", "red apple", "green apple"]), atol=1e-6)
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
