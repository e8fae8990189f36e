"""Camera axis conventions. Own module (numpy only) so the synthetic-scene writer shares the flip with the ScanNet
importer without importing the importer (and so without making every synth stage depend on it in dvc.yaml)."""

from __future__ import annotations

import numpy as np


def opencv_from_blender(c2w: np.ndarray) -> np.ndarray:
    """Blender/NeRF camera-to-world (camera y up, z backwards) -> OpenCV (y down, z forward): negate the camera y
    and z axes, i.e. columns 1, 2 of the rotation. Its own inverse, hence also `blender_from_opencv`."""
    out = np.array(c2w, dtype=np.float64, copy=True)
    out[:3, 1:3] *= -1.0
    return out


blender_from_opencv = opencv_from_blender  # the same flip (OpenGaussian's colmap -> blender step)
