from __future__ import annotations

import os
import pickle
from functools import partial

import numpy as np
import pytest
import torch
from segment_anything import SamAutomaticMaskGenerator
from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

from pipeline.core.errors import InputError, ParamError
from pipeline.preprocess.encoders.base import LEVELS, segmap
from pipeline.preprocess.encoders.sam import SamSegmenter, SamSettings, langsplat_resize, langsplat_size, load_sam

H, W = 48, 64


def tiny_sam(seed: int = 0) -> Sam:
    """~60k-parameter SAM (ecosystem facts §5) with random weights."""
    torch.manual_seed(seed)
    s, p, d = 64, 8, 32
    return Sam(
        image_encoder=ImageEncoderViT(img_size=s, patch_size=p, embed_dim=32, depth=2, num_heads=2, mlp_ratio=2,
                                      out_chans=d, qkv_bias=True, use_rel_pos=True, window_size=4,
                                      global_attn_indexes=(1,), norm_layer=partial(torch.nn.LayerNorm, eps=1e-6)),
        prompt_encoder=PromptEncoder(embed_dim=d, image_embedding_size=(s // p, s // p), input_image_size=(s, s),
                                     mask_in_chans=4),
        mask_decoder=MaskDecoder(num_multimask_outputs=3, transformer=TwoWayTransformer(depth=1, embedding_dim=d,
                                 mlp_dim=64, num_heads=2), transformer_dim=d, iou_head_depth=2, iou_head_hidden_dim=32),
        pixel_mean=[123.675, 116.28, 103.53], pixel_std=[58.395, 57.12, 57.375]).eval()


def _image(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((H, W, 3), np.uint8)
    img[5:30, 8:40] = [200, 30, 30]
    img[20:45, 30:60] = [30, 200, 60]
    return (img + rng.integers(0, 30, img.shape)).astype(np.uint8)


def test_tiny_sam_end_to_end_level_structure():
    st = SamSettings(points_per_side=4, points_per_batch=8, pred_iou_thresh=0.0, stability_score_thresh=0.0,
                     min_mask_region_area=10, nms_score=-1e9)
    vm = SamSegmenter(st, sam=tiny_sam(), device="cpu").segment(_image(), "frame_00001")
    assert list(vm.levels) == list(LEVELS)
    for lv in vm.levels.values():
        assert lv.masks.shape[1:] == (H, W) and lv.masks.dtype == bool
        assert lv.boxes.shape == (len(lv), 4) and lv.boxes.dtype == np.float32
        assert lv.scores.dtype == np.float32
        seg = segmap(lv)
        assert seg.dtype == np.int32 and seg.shape == (H, W) and seg.min() >= -1 and seg.max() == len(lv) - 1
    assert sum(len(lv) for lv in vm.levels.values()) > 0


def test_nothing_passes_gives_empty_levels():
    st = SamSettings(points_per_side=4, points_per_batch=8, pred_iou_thresh=1e9)
    vm = SamSegmenter(st, sam=tiny_sam(), device="cpu", levels=("default", "s", "m", "l")).segment(_image(), "x")
    assert list(vm.levels) == list(LEVELS)
    for lv in vm.levels.values():
        assert len(lv) == 0 and lv.masks.shape == (0, H, W)
        assert (segmap(lv) == -1).all()
    # masks that pass SAM but fail LangSplat's score threshold: also empty, no IndexError
    st = SamSettings(points_per_side=4, points_per_batch=8, pred_iou_thresh=0.0, stability_score_thresh=0.0,
                     min_mask_region_area=10, nms_score=1e9)
    vm = SamSegmenter(st, sam=tiny_sam(), device="cpu", levels=("s", "l")).segment(_image(), "x")
    assert list(vm.levels) == ["s", "l"] and all(len(lv) == 0 for lv in vm.levels.values())


# --- every stream equals stock SamAutomaticMaskGenerator, with a predictor that gives structured masks -----------
LABELS = np.zeros((H, W), np.int64)
LABELS[5:30, 8:40] = 1
LABELS[20:45, 30:60] = 2
LABELS[0:12, 44:64] = 3


def _fake_predict(predictor, only: int | None):
    """s: disc r=3.5 around the point, m: disc r=8.5, l: the labelled object under the point; IoU preds vary."""

    def predict_torch(point_coords, point_labels, boxes=None, mask_input=None, multimask_output=True,
                      return_logits=False):
        oh, ow = predictor.original_size
        ih, iw = predictor.input_size
        p = point_coords[:, 0, :].double().cpu() * torch.tensor([ow / iw, oh / ih], dtype=torch.float64)  # [B, 2]
        yy, xx = torch.meshgrid(torch.arange(oh, dtype=torch.float64), torch.arange(ow, dtype=torch.float64),
                                indexing="ij")
        d = ((xx[None] - p[:, 0, None, None]) ** 2 + (yy[None] - p[:, 1, None, None]) ** 2).sqrt()  # [B, h, w]
        x0, y0 = predictor.crop_box[:2]
        lab = torch.as_tensor(LABELS[y0:y0 + oh, x0:x0 + ow])
        pi = p.round().long()
        pi[:, 0].clamp_(0, ow - 1)
        pi[:, 1].clamp_(0, oh - 1)
        obj = lab[pi[:, 1], pi[:, 0]]  # [B]
        same = (lab[None] == obj[:, None, None]).double() * 2 - 1
        logits = torch.stack([(3.5 - d) * 10, (8.5 - d) * 10, same * 3 + 0.01 * (xx[None] % 3)], 1).float()
        iou = torch.stack([0.6 + 0.3 * p[:, 0] / ow, 0.8 + 0.1 * p[:, 1] / oh,
                           0.95 - 0.2 * (obj == 0).double()], 1).float()  # [B, 3]
        if only is not None:
            logits, iou = logits[:, only:only + 1], iou[:, only:only + 1]
        return logits.to(point_coords.device), iou.to(point_coords.device), None

    return predict_torch


def _patch(gen, only: int | None = None):
    """Swap in the fake predictor and let it know the crop being processed."""
    gen.predictor.predict_torch = _fake_predict(gen.predictor, only)
    orig = gen._process_crop

    def process_crop(image, crop_box, *a, **k):
        gen.predictor.crop_box = crop_box
        return orig(image, crop_box, *a, **k)

    gen._process_crop = process_crop
    return gen


def test_streams_equal_stock_generator_per_stream():
    img = np.random.default_rng(0).integers(0, 255, (H, W, 3)).astype(np.uint8)
    st = SamSettings(points_per_side=8, points_per_batch=20, min_mask_region_area=10)
    streams = _patch(SamSegmenter(st, sam=tiny_sam(), device="cpu")).generate_streams(img)
    for level, only in [("default", None), ("s", 0), ("m", 1), ("l", 2)]:
        stock = _patch(SamAutomaticMaskGenerator(tiny_sam(), points_per_side=8, points_per_batch=20,
                                                 pred_iou_thresh=0.7, stability_score_thresh=0.85, crop_n_layers=1,
                                                 min_mask_region_area=10), only)
        ref = stock.generate(img)
        got = streams[level]
        assert len(ref) == len(got.masks) > 0, level
        for r, m, b, i, s, c in zip(ref, got.masks, got.boxes, got.predicted_iou, got.stability_score,
                                    got.crop_boxes):
            np.testing.assert_array_equal(r["segmentation"], m)
            np.testing.assert_allclose(r["bbox"], b)
            np.testing.assert_allclose(r["crop_box"], c)
            assert r["predicted_iou"] == pytest.approx(float(i)) and r["stability_score"] == pytest.approx(float(s))
    assert len(streams["default"].masks) > len(streams["l"].masks)
    vm = _patch(SamSegmenter(st, sam=tiny_sam(), device="cpu")).masks_from_streams(streams)
    for level, lv in vm.levels.items():
        assert 0 < len(lv) <= len(streams[level].masks)
        assert (lv.scores > 0.7).all()


# --- checkpoints -------------------------------------------------------------------------------------------------
def test_missing_checkpoint_names_the_file(tmp_path):
    with pytest.raises(InputError, match="sam_vit_h_4b8939.pth"):
        load_sam("vit_h", tmp_path / "ckpts" / "sam_vit_h_4b8939.pth")
    with pytest.raises(InputError, match="sam_vit_h_4b8939.pth"):
        SamSegmenter(SamSettings(checkpoint=str(tmp_path / "nope.pth")), device="cpu")
    with pytest.raises(InputError, match="sam_vit_b_01ec64.pth"):
        load_sam("vit_b", None)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_corrupt_checkpoint_is_an_input_error(tmp_path):
    bad = tmp_path / "sam_vit_h_4b8939.pth"
    bad.write_bytes(os.urandom(4096))
    with pytest.raises(InputError, match=str(bad)):
        load_sam("vit_h", bad)
    evil = tmp_path / "evil.pth"  # a pickle that would run code: refused by weights_only=True
    evil.write_bytes(pickle.dumps(partial(print, "pwned")))
    with pytest.raises(InputError, match="evil.pth"):
        load_sam("vit_h", evil)


def test_checkpoint_of_another_model_is_an_input_error(tmp_path):
    other = tmp_path / "sam_vit_b_01ec64.pth"
    torch.save({"image_encoder.pos_embed": torch.zeros(1, 2, 2, 8)}, other)
    with pytest.raises(InputError, match="does not fit model_type vit_b"):
        load_sam("vit_b", other)


def test_settings_validation():
    with pytest.raises(ParamError, match="model_type"):
        SamSettings(model_type="vit_x")
    with pytest.raises(ParamError, match="levels"):
        SamSegmenter(SamSettings(), sam=tiny_sam(), device="cpu", levels=("s", "xl"))
    with pytest.raises(ParamError, match="points_per_side"):
        SamSettings(points_per_side=0)


def test_langsplat_resize_rule():
    assert langsplat_size(1440, 1080) == (1440, 1080)  # not taller than 1080: unchanged
    assert langsplat_size(1920, 1440) == (1440, 1080)
    assert langsplat_size(3000, 2000) == (1620, 1080)  # the rule looks at the height
    assert langsplat_size(1000, 500, resolution=250) == (250, 125)
    img = np.zeros((1440, 1920, 3), np.uint8)
    assert langsplat_resize(img).shape == (1080, 1440, 3)
    small = np.zeros((10, 20, 3), np.uint8)
    assert langsplat_resize(small) is small


def test_mask_box_equals_segment_anything_batched_mask_to_box():
    from segment_anything.utils.amg import batched_mask_to_box

    from pipeline.preprocess.encoders.sam import mask_box

    rng = np.random.default_rng(5)
    masks = [rng.random((37, 53)) < p for p in (0.0, 0.001, 0.01, 0.5, 1.0)]
    blob = np.zeros((37, 53), bool)
    blob[3:9, 40:52] = True
    masks += [blob, np.eye(37, 53, dtype=bool)]
    for m in masks:
        ref = batched_mask_to_box(torch.as_tensor(m))
        got = torch.as_tensor(mask_box(m))
        assert got.dtype == ref.dtype and torch.equal(got, ref), (m.sum(), got, ref)
