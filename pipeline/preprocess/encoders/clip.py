"""OpenCLIP image/text encoder with LangSplat's crop preprocessing, strictly offline.

Weights are never downloaded: a pretrained tag is resolved to a file already in the local Hugging Face cache
(or open_clip's URL cache), a path is used as is, and anything missing is an InputError saying what to place
where. fp16 weights on CUDA (LangSplat loads precision="fp16"), fp32 on CPU. Features are L2-normalised in fp32
(LangSplat normalises the fp16 output in fp16; the difference is at fp16 rounding level).
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.core.errors import InputError, ParamError
from pipeline.preprocess.encoders.base import LevelMasks, resolve_device
from pipeline.preprocess.encoders.crops import CROP, mask_crops, normalize_crops

_WEIGHT_SUFFIXES = {".bin", ".pt", ".pth", ".safetensors", ".ckpt"}
_HF_WEIGHTS = "open_clip_pytorch_model.bin"
_HF_SAFE_WEIGHTS = "open_clip_model.safetensors"


def _offline() -> None:
    """Forbid hub access for this process, also when huggingface_hub was imported before us."""
    os.environ["HF_HUB_OFFLINE"] = "1"
    try:
        import huggingface_hub.constants as hc

        hc.HF_HUB_OFFLINE = True
    except ImportError:  # pragma: no cover - open_clip depends on it
        pass


def _hf_candidates(filename: str) -> list[str]:
    """Files open_clip would fetch for a hub entry, safetensors first (as open_clip's download_pretrained_from_hf)."""
    if not filename or filename == _HF_WEIGHTS:
        return [_HF_SAFE_WEIGHTS, _HF_WEIGHTS]
    if filename.endswith((".bin", ".pth")):
        return [filename[:-4] + ".safetensors", filename]
    return [filename]


def resolve_pretrained(model: str, pretrained: str | None, cache_dir: str | None = None) -> tuple[str | None, dict]:
    """(local weights file or None for random init, open_clip's pretrained cfg of the tag or {})."""
    _offline()
    import open_clip

    if pretrained is None or pretrained == "":
        return None, {}
    path = Path(pretrained).expanduser()
    if path.is_file():
        return str(path), {}
    if os.sep in pretrained or path.suffix in _WEIGHT_SUFFIXES:
        raise InputError(f"CLIP checkpoint {path} not found: place the open_clip weights of {model} there")
    cfg = open_clip.get_pretrained_cfg(model, pretrained)
    if not cfg:
        tags = open_clip.list_pretrained_tags_by_model(model)
        raise ParamError(f"pretrained: {pretrained!r} is neither a file nor an open_clip tag of {model} (tags: {tags})")
    hub = cfg.get("hf_hub", "")
    if hub:
        from huggingface_hub import try_to_load_from_cache
        from huggingface_hub.constants import HF_HUB_CACHE

        repo, filename = os.path.split(hub)
        names = _hf_candidates(filename)
        for name in names:
            hit = try_to_load_from_cache(repo, name, cache_dir=cache_dir)
            if isinstance(hit, str) and os.path.isfile(hit):
                return hit, cfg
        raise InputError(f"open_clip weights {model}/{pretrained} are not in the Hugging Face cache "
                         f"{cache_dir or HF_HUB_CACHE}: place {repo}/{names[0]} there (huggingface-cli download "
                         f"{repo} {names[0]}) or pass the weights file path as pretrained")
    url = cfg.get("url", "")
    target = Path(cache_dir or os.path.expanduser("~/.cache/clip")) / os.path.basename(url)
    if url and target.is_file():
        return str(target), cfg
    raise InputError(f"open_clip weights {model}/{pretrained} not found: place {os.path.basename(url) or 'them'} "
                     f"at {target} or pass the weights file path as pretrained")


class OpenClipEncoder:
    """TextEncoder + ImageEncoder + MaskEmbedder over an OpenCLIP model (ViT-B-16 / laion2b_s34b_b88k by default)."""

    def __init__(self, model: str = "ViT-B-16", pretrained: str | None = "laion2b_s34b_b88k",
                 device: str | torch.device | None = None, batch_size: int = 256, cache_dir: str | None = None,
                 crop_workers: int = 4):
        _offline()
        import open_clip

        if batch_size < 1:
            raise ParamError(f"batch_size: must be >= 1, got {batch_size}")
        self.device = resolve_device(device)
        self.batch_size = int(batch_size)
        self.crop_workers = int(crop_workers)
        self.dtype = torch.float16 if self.device.type == "cuda" else torch.float32
        if open_clip.get_model_config(model) is None:
            raise ParamError(f"model: {model!r} is not an open_clip model config (known: {open_clip.list_models()})")
        ckpt, cfg = resolve_pretrained(model, pretrained, cache_dir)
        try:
            net = open_clip.create_model(model, pretrained=ckpt, precision="fp16" if self.dtype == torch.float16
                                         else "fp32", device=self.device, force_quick_gelu=bool(cfg.get("quick_gelu")),
                                         cache_dir=cache_dir)
        except Exception as e:  # a corrupt file or weights of another architecture
            if ckpt is None:
                raise
            raise InputError(f"CLIP checkpoint {ckpt} cannot be loaded into {model} ({type(e).__name__})") from None
        self.model = net.eval()
        self.tokenizer = open_clip.get_tokenizer(model)
        self.dim = int(open_clip.get_model_config(model)["embed_dim"])
        size = self.model.visual.image_size
        self.image_size = tuple(size) if isinstance(size, (tuple, list)) else (int(size), int(size))

    @torch.inference_mode()
    def _encode_batch(self, crops: np.ndarray) -> np.ndarray:
        x = normalize_crops(crops, dtype=torch.float32, device=self.device)  # [B, 3, S, S]
        if tuple(x.shape[-2:]) != self.image_size:  # LangSplat's Resize((224,224)) is a no-op for ViT-B-16
            x = F.interpolate(x, size=self.image_size, mode="bilinear", align_corners=False, antialias=True)
        f = self.model.encode_image(x.to(self.dtype)).float()  # [B, dim]
        return F.normalize(f, dim=-1).cpu().numpy().astype(np.float32)

    def encode_crops(self, crops: np.ndarray) -> np.ndarray:
        """ImageEncoder: crops uint8 [B,224,224,3] (or float32 already /255) -> [B, dim] unit float32."""
        out = [self._encode_batch(crops[i:i + self.batch_size]) for i in range(0, len(crops), self.batch_size)]
        return np.concatenate(out) if out else np.zeros((0, self.dim), np.float32)

    @torch.inference_mode()
    def encode_text(self, texts: list[str]) -> np.ndarray:
        """TextEncoder: raw strings (no prompt template) -> [Q, dim] unit float32."""
        if not texts:
            return np.zeros((0, self.dim), np.float32)
        tok = self.tokenizer(list(texts)).to(self.device)  # [Q, context]
        f = self.model.encode_text(tok).float()
        return F.normalize(f, dim=-1).cpu().numpy().astype(np.float32)

    def embed_masks(self, image: np.ndarray, level: LevelMasks, view_index: int = 0) -> np.ndarray:
        """MaskEmbedder: LangSplat crops of one level's masks -> [M, dim]."""
        return self.encode_crops(mask_crops(image, level.masks, level.boxes, workers=self.crop_workers))

    def _crops_prefetched(self, items: Iterable[tuple[np.ndarray, LevelMasks]], depth: int = 2) -> Iterator[np.ndarray]:
        """Crops of each item, built in a background thread `depth` items ahead, so the CPU crops the next
        levels while the GPU encodes."""
        it = iter(items)
        with ThreadPoolExecutor(max_workers=1) as pool:
            pending: deque = deque()

            def submit() -> None:
                nxt = next(it, None)
                if nxt is not None:
                    image, level = nxt
                    pending.append(pool.submit(mask_crops, image, level.masks, level.boxes, CROP, self.crop_workers))

            for _ in range(depth):
                submit()
            while pending:
                crops = pending.popleft().result()
                submit()
                yield crops

    def embed_many(self, items: Iterable[tuple[np.ndarray, LevelMasks]]) -> Iterator[np.ndarray]:
        """[M_i, dim] per (image, level) item, in order; crops of consecutive items share full batches."""
        sizes: list[int] = []  # masks of the items not yet returned
        crops: list[np.ndarray] = []  # pending crops, uint8 [n, 224, 224, 3] pieces
        feats: list[np.ndarray] = []  # encoded rows not yet returned
        n_crops = n_feats = 0
        for c in self._crops_prefetched(items):
            sizes.append(len(c))
            crops.append(c)
            n_crops += len(c)
            while n_crops >= self.batch_size:
                allc = np.concatenate(crops)
                feats.append(self._encode_batch(allc[:self.batch_size]))
                n_feats += self.batch_size
                crops, n_crops = [allc[self.batch_size:]], n_crops - self.batch_size
            while sizes and sizes[0] <= n_feats:
                allf = np.concatenate(feats) if feats else np.zeros((0, self.dim), np.float32)
                yield allf[:sizes[0]]
                feats, n_feats = [allf[sizes[0]:]], n_feats - sizes[0]
                sizes.pop(0)
        if n_crops:
            feats.append(self.encode_crops(np.concatenate(crops)))
        allf = np.concatenate(feats) if feats else np.zeros((0, self.dim), np.float32)
        for n in sizes:
            yield allf[:n]
            allf = allf[n:]


__all__ = ["CROP", "OpenClipEncoder", "resolve_pretrained"]
