from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from pipeline.core.errors import InputError, ParamError
from pipeline.preprocess.encoders.base import LevelMasks, masks_to_boxes_xywh
from pipeline.preprocess.encoders.clip import OpenClipEncoder, resolve_pretrained

TINY = "opengaff-tiny-clip"
DIM = 32


@pytest.fixture(scope="module")
def tiny_name(tmp_path_factory):
    """A ~3M-parameter CLIP config (ecosystem facts §4) at 224 px, registered with open_clip; random init."""
    import open_clip

    cfg = {"embed_dim": DIM, "vision_cfg": {"image_size": 224, "layers": 2, "width": 64, "patch_size": 32,
                                           "head_width": 32},
           "text_cfg": {"context_length": 16, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 2}}
    path = tmp_path_factory.mktemp("clipcfg") / f"{TINY}.json"
    path.write_text(json.dumps(cfg))
    open_clip.add_model_config(path)
    return TINY


@pytest.fixture(scope="module")
def enc(tiny_name):
    torch.manual_seed(0)
    return OpenClipEncoder(tiny_name, pretrained=None, device="cpu", batch_size=4)


def _level(rng, n=5, h=30, w=40):
    masks = np.zeros((n, h, w), bool)
    for i in range(n):
        y0, x0 = rng.integers(0, h - 5), rng.integers(0, w - 5)
        masks[i, y0:y0 + rng.integers(3, h), x0:x0 + rng.integers(3, w)] = True
    return LevelMasks(masks, masks_to_boxes_xywh(masks), np.ones(n, np.float32))


def test_dims_offline_and_unit_norm(enc):
    assert os.environ.get("HF_HUB_OFFLINE") == "1"
    assert enc.dim == DIM and enc.dtype == torch.float32
    crops = np.random.default_rng(0).integers(0, 256, (6, 224, 224, 3)).astype(np.uint8)
    f = enc.encode_crops(crops)
    assert f.shape == (6, DIM) and f.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), 1, atol=1e-5)
    np.testing.assert_allclose(enc.encode_crops(crops.astype(np.float32) / 255), f, atol=1e-5)
    t = enc.encode_text(["a red chair", "object", ""])
    assert t.shape == (3, DIM)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1, atol=1e-5)
    assert not np.allclose(t[0], t[1])
    assert enc.encode_text([]).shape == (0, DIM)


def test_batching_does_not_change_features(enc):
    crops = np.random.default_rng(1).integers(0, 256, (7, 224, 224, 3)).astype(np.uint8)
    f4 = enc.encode_crops(crops)
    enc.batch_size = 7
    try:
        f7 = enc.encode_crops(crops)
    finally:
        enc.batch_size = 4
    np.testing.assert_allclose(f4, f7, atol=1e-5)


def test_embed_many_equals_per_level(enc):
    rng = np.random.default_rng(2)
    items = []
    for n in (3, 0, 6, 1):
        img = rng.integers(0, 256, (30, 40, 3)).astype(np.uint8)
        items.append((img, _level(rng, n)))
    many = list(enc.embed_many(items))
    assert [len(f) for f in many] == [3, 0, 6, 1]
    for (img, lv), f in zip(items, many):
        np.testing.assert_allclose(f, enc.embed_masks(img, lv, 0), atol=1e-5)


def test_local_checkpoint_roundtrip(tiny_name, enc, tmp_path):
    ck = tmp_path / "tiny.pt"
    torch.save(enc.model.state_dict(), ck)
    again = OpenClipEncoder(tiny_name, pretrained=str(ck), device="cpu")
    np.testing.assert_allclose(again.encode_text(["green apple"]), enc.encode_text(["green apple"]), atol=1e-6)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(os.urandom(1000))
    with pytest.raises(InputError, match="bad.pt"):
        OpenClipEncoder(tiny_name, pretrained=str(bad), device="cpu")


def test_missing_weights_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="missing.safetensors"):
        resolve_pretrained("ViT-B-16", str(tmp_path / "missing.safetensors"))
    with pytest.raises(InputError, match="laion/CLIP-ViT-B-16-laion2B-s34B-b88K"):
        resolve_pretrained("ViT-B-16", "laion2b_s34b_b88k", cache_dir=str(tmp_path))  # empty cache: no download
    with pytest.raises(ParamError, match="pretrained"):
        resolve_pretrained("ViT-B-16", "no_such_tag")
    with pytest.raises(ParamError, match="model"):
        OpenClipEncoder("no-such-model", pretrained=None, device="cpu")


def test_tag_resolves_to_the_local_hf_cache(tmp_path):
    repo = tmp_path / "models--laion--CLIP-ViT-B-16-laion2B-s34B-b88K"
    rev = "0" * 40
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(rev)
    snap = repo / "snapshots" / rev
    snap.mkdir(parents=True)
    (snap / "open_clip_pytorch_model.bin").write_bytes(b"x")
    path, cfg = resolve_pretrained("ViT-B-16", "laion2b_s34b_b88k", cache_dir=str(tmp_path))
    assert path == str(snap / "open_clip_pytorch_model.bin") and cfg["hf_hub"].startswith("laion/")
    (snap / "open_clip_model.safetensors").write_bytes(b"y")  # safetensors preferred, as open_clip does
    assert resolve_pretrained("ViT-B-16", "laion2b_s34b_b88k", cache_dir=str(tmp_path))[0].endswith(".safetensors")
