"""LangSplat's CLIP crop of a mask (`get_seg_img` + `pad_img` + `cv2.resize` + /255 + OpenAI normalisation).

Geometry, per mask with SAM box XYWH (w = x_max - x_min, so the crop drops the mask's last row/column, as in
LangSplat): pixels outside the mask -> black; crop `img[y:y+h, x:x+w]` with int32(box); zero-pad to a square of
side L = max(h, w) with the crop at offset (L - short) // 2 along the short side (so an odd difference puts the
extra black row/column at the bottom/right); resize to 224x224 with cv2 INTER_LINEAR on uint8.
A box with h = 0 or w = 0 (a one-row/column mask) gives an all-black crop: LangSplat's result when one side is 0,
and its cv2.resize error when both are.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import torch

CROP = 224
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)  # OpenAI CLIP constants (LangSplat preprocess.py)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def crop_geometry(box_xywh: np.ndarray) -> tuple[int, int, int, int]:
    """int32(box) as LangSplat casts it: (x, y, w, h)."""
    x, y, w, h = (int(v) for v in np.int32(box_xywh))
    return x, y, w, h


def mask_crop(image: np.ndarray, mask: np.ndarray, box_xywh: np.ndarray, size: int = CROP) -> np.ndarray:
    """uint8 [size,size,3] crop of one mask. Only the bbox window is touched (LangSplat copies the whole image),
    with cv2's SIMD masking and padding: ~15x faster than numpy on large boxes, same pixels."""
    x, y, w, h = crop_geometry(box_xywh)
    win = image[y:y + h, x:x + w]  # [h', w', 3] (slicing clips at the image edge, as in LangSplat)
    hh, ww = win.shape[:2]
    if hh == 0 or ww == 0:  # LangSplat: an all-black square (or a cv2 error when both are 0)
        return np.zeros((size, size, 3), np.uint8)
    keep = np.ascontiguousarray(mask[y:y + h, x:x + w]).view(np.uint8)  # [h', w'] 0/1
    crop = cv2.bitwise_and(win, win, mask=keep)  # outside the mask -> black
    side = max(hh, ww)
    if hh > ww:
        left = (hh - ww) // 2
        sq = cv2.copyMakeBorder(crop, 0, 0, left, side - ww - left, cv2.BORDER_CONSTANT, value=0)
    else:
        top = (ww - hh) // 2
        sq = cv2.copyMakeBorder(crop, top, side - hh - top, 0, 0, cv2.BORDER_CONSTANT, value=0)
    return cv2.resize(sq, (size, size), interpolation=cv2.INTER_LINEAR)


def mask_crops(image: np.ndarray, masks: np.ndarray, boxes: np.ndarray, size: int = CROP,
               workers: int = 1) -> np.ndarray:
    """uint8 [M,size,size,3] crops of all masks [M,H,W] with boxes [M,4] XYWH.

    workers > 1 crops in threads (numpy slicing and cv2.resize release the GIL); results are placed by index,
    so the output does not depend on the thread count.
    """
    n = masks.shape[0]
    out = np.zeros((n, size, size, 3), np.uint8)

    def one(i: int) -> None:
        out[i] = mask_crop(image, masks[i], boxes[i], size)

    if workers > 1 and n > 1:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(one, range(n)))
    else:
        for i in range(n):
            one(i)
    return out


def mask_crop_reference(image: np.ndarray, mask: np.ndarray, box_xywh: np.ndarray) -> np.ndarray:
    """LangSplat's get_seg_img + pad_img + cv2.resize, transcribed. Slow (copies the image); for tests."""
    img = image.copy()
    img[mask == 0] = np.array([0, 0, 0], dtype=np.uint8)
    x, y, w, h = np.int32(box_xywh)
    seg_img = img[y:y + h, x:x + w, ...]
    hh, ww, _ = seg_img.shape
    side = max(ww, hh)
    pad = np.zeros((side, side, 3), dtype=np.uint8)
    if hh > ww:
        pad[:, (hh - ww) // 2:(hh - ww) // 2 + ww, :] = seg_img
    else:
        pad[(ww - hh) // 2:(ww - hh) // 2 + hh, :, :] = seg_img
    return cv2.resize(pad, (224, 224))


def normalize_crops(crops: torch.Tensor | np.ndarray, dtype: torch.dtype = torch.float32,
                    device: str | torch.device | None = None) -> torch.Tensor:
    """[B,S,S,3] uint8 (0..255) or float (already /255) -> [B,3,S,S] CLIP input: /255 then OpenAI mean/std."""
    t = torch.as_tensor(crops)
    if device is not None:
        t = t.to(device)
    if t.dtype == torch.uint8:
        t = t.to(torch.float32) / 255.0
    else:
        t = t.to(torch.float32)
    mean = torch.tensor(CLIP_MEAN, dtype=torch.float32, device=t.device)
    std = torch.tensor(CLIP_STD, dtype=torch.float32, device=t.device)
    t = (t - mean) / std  # [B, S, S, 3]
    return t.permute(0, 3, 1, 2).contiguous().to(dtype)  # [B, 3, S, S]
