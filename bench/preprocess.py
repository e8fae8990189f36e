"""Per-image preprocessing time at LangSplat settings: SAM segment parts, CLIP embed, and the mask NMS alone.

Random weights (no checkpoints are downloaded) make SAM's masks degenerate, so the whole generator's time means
nothing (reference/gpu_floors.md); its parts are timed on one 1440x1080 image (a 1080p view as LangSplat resizes
it) instead, with counts of a real image:
- encoder: SamPredictor.set_image for each of the 5 crops of crop_n_layers 1 (vit_h, fp32 as SamSegmenter runs it);
- decoder: SamSegmenter's per-batch step (prompt decoder, IoU/stability filters, boxes, RLE) over every prompt
  batch of every crop (32x32 points, 64 a batch);
- post-processing: SAM's small-region clean-up + box NMS (`SamSegmenter._postprocess`) of 3 x M synthetic masks
  (the s/m/l streams; `default` shares them), and LangSplat's mask NMS of M masks per level for the 4 levels;
- embed: OpenCLIP ViT-B-16 (random, fp16 on CUDA) on the LangSplat crops of M masks per level for 4 levels
  through `embed_many` (crops in threads while the GPU encodes), reported as masks/s.
M (--masks, default 300 per level) masks are random ellipses with holes and specks (realistic shapes and sizes).
The NMS-alone figure runs `langsplat_mask_nms` on 300 full-resolution masks from host memory (as the segmenter
calls it) and from GPU memory.

    python -m bench.preprocess [--masks 300] [--parts sam,post,embed,nms]
    python -m bench.preprocess --smoke
"""

from __future__ import annotations

import json
import sys
import tempfile
from functools import partial
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2
import numpy as np
import torch

from bench.common import Report, parser, setup, time_fn, wall
from pipeline.preprocess.encoders.base import LevelMasks, masks_to_boxes_xywh
from pipeline.preprocess.encoders.crops import mask_crops
from pipeline.preprocess.encoders.nms import langsplat_mask_nms

N_LEVELS = 4
TARGET_IMAGE, TARGET_NMS = "<= 5 s", "<= 50 ms"


def synthetic_masks(m: int, h: int, w: int, seed: int) -> np.ndarray:
    """bool [m, h, w]: ellipses of 0.05%..25% of the image, some with a hole, some with specks outside."""
    rng = np.random.default_rng(seed)
    out = np.zeros((m, h, w), bool)
    for i in range(m):
        a = np.zeros((h, w), np.uint8)
        area = h * w * 10 ** rng.uniform(-3.3, -0.6)
        ax = np.sqrt(area / np.pi) * np.exp(rng.uniform(-0.5, 0.5, 2))
        centre = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        cv2.ellipse(a, centre, (max(1, int(ax[0])), max(1, int(ax[1]))), rng.uniform(0, 180), 0, 360, 1, -1)
        if rng.random() < 0.3:  # a hole
            cv2.circle(a, centre, max(1, int(ax.min() / 4)), 0, -1)
        for _ in range(int(rng.integers(0, 4))):  # specks (islands)
            cv2.circle(a, (int(rng.uniform(0, w)), int(rng.uniform(0, h))), int(rng.integers(1, 5)), 1, -1)
        out[i] = a.astype(bool)
    return out


def tiny_sam():
    """A few-thousand-parameter SAM from the library's own classes (smoke runs on CPU)."""
    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    s, p, d = 64, 8, 32
    encoder = ImageEncoderViT(img_size=s, patch_size=p, embed_dim=32, depth=2, num_heads=2, mlp_ratio=2, out_chans=d,
                              qkv_bias=True, use_rel_pos=True, window_size=4, global_attn_indexes=(1,),
                              norm_layer=partial(torch.nn.LayerNorm, eps=1e-6))
    grid = (s // p, s // p)
    prompts = PromptEncoder(embed_dim=d, image_embedding_size=grid, input_image_size=(s, s), mask_in_chans=4)
    decoder = MaskDecoder(num_multimask_outputs=3, transformer_dim=d, iou_head_depth=2, iou_head_hidden_dim=32,
                          transformer=TwoWayTransformer(depth=1, embedding_dim=d, mlp_dim=64, num_heads=2))
    return Sam(image_encoder=encoder, prompt_encoder=prompts, mask_decoder=decoder,
               pixel_mean=[123.675, 116.28, 103.53], pixel_std=[58.395, 57.12, 57.375])


def tiny_clip_name() -> str:
    """Register a ~3M-parameter open_clip config at 224 px (smoke runs on CPU)."""
    import open_clip

    name = "bench-tiny-clip"
    cfg = {"embed_dim": 32, "vision_cfg": {"image_size": 224, "layers": 2, "width": 64, "patch_size": 32,
                                           "head_width": 32},
           "text_cfg": {"context_length": 16, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 2}}
    path = Path(tempfile.mkdtemp(prefix="bench-clip-")) / f"{name}.json"
    path.write_text(json.dumps(cfg))
    open_clip.add_model_config(path)
    return name


def bench_sam(rep: Report, dev: torch.device, image: np.ndarray, smoke: bool) -> float:
    """SAM's model parts on one image: encoder per crop, decoder + filters per prompt batch -> seconds."""
    from segment_anything import build_sam_vit_h
    from segment_anything.utils.amg import batch_iterator, generate_crop_boxes

    from pipeline.preprocess.encoders.sam import SamSegmenter, SamSettings

    st = SamSettings(points_per_side=4) if smoke else SamSettings()
    torch.manual_seed(0)
    seg = SamSegmenter(st, sam=tiny_sam() if smoke else build_sam_vit_h(checkpoint=None), device=dev)
    h, w = image.shape[:2]
    boxes, layers = generate_crop_boxes((h, w), st.crop_n_layers, st.crop_overlap_ratio)
    enc = dec = 0.0
    n_batches = 0
    for i, (box, layer) in enumerate(zip(boxes, layers)):
        x0, y0, x1, y1 = box
        crop = image[y0:y1, x0:x1]
        if i == 0:
            seg.predictor.set_image(crop)  # warm-up (cuDNN/cuBLAS choices)
        with torch.no_grad(), wall(dev) as t:
            seg.predictor.set_image(crop)
        enc += t["s"]
        pts = seg.point_grids[layer] * np.array(crop.shape[:2])[None, ::-1]
        with torch.no_grad(), wall(dev) as t:
            for (b,) in batch_iterator(st.points_per_batch, pts):
                seg._process_batch(b, crop.shape[:2], box, (h, w))
                n_batches += 1
        dec += t["s"]
    seg.predictor.reset_image()
    rep.config["sam"] = {"model": "tiny" if smoke else "vit_h (random weights, fp32)", "crops": len(boxes),
                         "prompt_batches": n_batches, "prompts": n_batches * st.points_per_batch}
    rep.add("sam_encoder_s", f"SAM encoder, {len(boxes)} crops", enc, "s")
    rep.add("sam_decoder_s", f"SAM decoder + filters, {n_batches} batches of {st.points_per_batch} prompts", dec, "s")
    return enc + dec


def bench_post(rep: Report, dev: torch.device, masks: np.ndarray) -> float:
    """What follows the model, on synthetic masks: SAM's small-region clean-up + box NMS for the s/m/l streams
    (`default` reuses their clean-ups through the segmenter's cache), LangSplat's mask NMS per level -> seconds."""
    from segment_anything.utils.amg import mask_to_rle_pytorch

    from pipeline.preprocess.encoders.sam import SamSegmenter, SamSettings

    st = SamSettings()
    seg = SamSegmenter(st, sam=tiny_sam(), device=dev)  # _postprocess never calls the model
    m = len(masks)
    rles = mask_to_rle_pytorch(torch.as_tensor(masks, device=dev))
    with wall(dev) as t:
        for _ in range(3):
            seg._postprocess(list(range(m)), rles, {})
    post = t["s"]
    with wall(dev) as t:
        for _ in range(N_LEVELS):
            langsplat_mask_nms(masks, np.linspace(1.0, 0.71, m), st.nms_iou, st.nms_score, st.nms_inner, device=dev)
    nms = t["s"]
    rep.config["post"] = {"post_masks": 3 * m, "nms_masks_per_level": m}
    rep.add("sam_post_s", f"small-region clean-up + box NMS of {3 * m} masks", post, "s")
    rep.add("sam_nms_s", f"LangSplat mask NMS, {N_LEVELS} levels x {m} masks", nms, "s")
    return post + nms


def bench_embed(rep: Report, dev: torch.device, image: np.ndarray, masks: np.ndarray, smoke: bool) -> float:
    from pipeline.preprocess.encoders.clip import OpenClipEncoder

    torch.manual_seed(0)
    enc = OpenClipEncoder(tiny_clip_name() if smoke else "ViT-B-16", pretrained=None, device=dev, batch_size=256)
    level = LevelMasks(masks, masks_to_boxes_xywh(masks), np.ones(len(masks), np.float32))
    items = [(image, level)] * N_LEVELS
    list(enc.embed_many(items[:1]))  # warm-up
    with wall(dev) as t:
        feats = list(enc.embed_many(items))
    n = sum(len(f) for f in feats)
    with wall(dev) as tc:
        crops = mask_crops(image, level.masks, level.boxes, workers=enc.crop_workers)
    with wall(dev) as te:
        enc.encode_crops(crops)
    rep.config["clip"] = {"model": "tiny" if smoke else "ViT-B-16 (random weights)", "dtype": str(enc.dtype),
                          "batch_size": enc.batch_size, "crop_workers": enc.crop_workers, "masks": n}
    rep.add("embed_s", f"embed, per image ({n} masks)", t["s"], "s")
    rep.add("embed_masks_per_s", "embed throughput (crops + CLIP, overlapped)", n / t["s"], "masks/s")
    rep.add("crop_masks_per_s", "crops alone (CPU threads)", len(masks) / tc["s"], "masks/s")
    rep.add("clip_masks_per_s", "CLIP encoder alone", len(masks) / te["s"], "masks/s")
    return t["s"]


def bench_nms(rep: Report, dev: torch.device, h: int, w: int, m: int, seed: int, smoke: bool) -> None:
    masks = synthetic_masks(m, h, w, seed + 7)
    scores = np.random.default_rng(seed).uniform(0.7, 1.0, m)
    warm, iters, reps = (1, 1, 2) if smoke or dev.type == "cpu" else (2, 5, 3)
    t = time_fn(lambda: langsplat_mask_nms(masks, scores, device=dev), dev, warmup=warm, iters=iters, repeats=reps)
    rep.add("nms_host_ms", f"mask NMS alone, {m} masks {w}x{h} from host memory", t.median, "ms", TARGET_NMS,
            extra=t.as_dict())
    if dev.type == "cuda":
        md, sd = torch.as_tensor(masks, device=dev), torch.as_tensor(scores, device=dev)
        t = time_fn(lambda: langsplat_mask_nms(md, sd), dev, warmup=warm, iters=iters, repeats=reps)
        rep.add("nms_device_ms", f"mask NMS alone, {m} masks already on the GPU", t.median, "ms", TARGET_NMS,
                extra=t.as_dict())


def main(argv: list[str] | None = None) -> dict:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--masks", type=int, default=None, help="masks per level (default 300; smoke 6)")
    p.add_argument("--size", default=None, help="WxH of the image (default 1440x1080; smoke 96x72)")
    p.add_argument("--parts", default="sam,post,embed,nms", help="which parts to run (sam: the model's; post: the "
                   "clean-up and NMS after it; embed; nms: the NMS-alone figure)")
    args = p.parse_args(argv)
    dev = setup(args)
    smoke = args.smoke
    m = args.masks or (6 if smoke else 300)
    w, h = (int(v) for v in (args.size or ("96x72" if smoke else "1440x1080")).split("x"))
    parts = {s.strip() for s in args.parts.split(",")}
    rep = Report("preprocess", dev, list(argv if argv is not None else sys.argv[1:]),
                 {"smoke": smoke, "width": w, "height": h, "masks_per_level": m, "levels": N_LEVELS,
                  "parts": sorted(parts)})
    image = np.random.default_rng(args.seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    masks = synthetic_masks(m, h, w, args.seed) if parts & {"post", "embed"} else None
    sam = bench_sam(rep, dev, image, smoke) if "sam" in parts else None
    post = bench_post(rep, dev, masks) if "post" in parts else None
    emb = bench_embed(rep, dev, image, masks, smoke) if "embed" in parts else None
    if sam is not None and post is not None:
        rep.add("segment_s", "segment, per image (sum of the parts)", sam + post, "s")
        if emb is not None:
            rep.add("segment_embed_s", "segment + embed, per image", sam + post + emb, "s", TARGET_IMAGE)
    if "nms" in parts:
        bench_nms(rep, dev, h, w, m if smoke else 300, args.seed, smoke)
    return rep.finish(args.out)


if __name__ == "__main__":
    main()
