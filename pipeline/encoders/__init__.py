"""Segmenters (SAM multi-level, oracle) and language encoders (OpenCLIP, oracle).

Only the light shared types are imported here; `pipeline.encoders.sam` (segment-anything, torchvision) and
`pipeline.encoders.clip` (open_clip) are imported by the stages that use them.
"""

from pipeline.encoders.base import (LEVELS, ImageEncoder, LevelMasks, MaskEmbedder, Segmenter, TextEncoder,
                                    ViewMasks, masks_to_boxes_xywh, resolve_device, segmap)

__all__ = ["LEVELS", "ImageEncoder", "LevelMasks", "MaskEmbedder", "Segmenter", "TextEncoder", "ViewMasks",
           "masks_to_boxes_xywh", "resolve_device", "segmap"]
