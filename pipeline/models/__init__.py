"""Scene models: the Gaussian parameter set, the Gaussian Feature Field, and PLY export."""

from __future__ import annotations

from pipeline.models.field import FourierEncoding, GaussianFeatureField
from pipeline.models.gaussians import (
    GAUSSIAN_KEYS,
    SH_C0,
    camera_centres,
    gaussians_from_numpy,
    gaussians_to_numpy,
    init_gaussians,
    knn_mean_dist,
    random_points_in_frusta,
    rgb_to_sh,
    scene_scale_from_cameras,
    sh_dc_to_rgb,
)

__all__ = [
    "GAUSSIAN_KEYS",
    "SH_C0",
    "FourierEncoding",
    "GaussianFeatureField",
    "camera_centres",
    "gaussians_from_numpy",
    "gaussians_to_numpy",
    "init_gaussians",
    "knn_mean_dist",
    "random_points_in_frusta",
    "rgb_to_sh",
    "scene_scale_from_cameras",
    "sh_dc_to_rgb",
]
