"""Benchmark metrics: LERF-OVS 2D (LangSplat), LERF-OVS 3D (OpenGaussian), ScanNet-style points (OpenGaussian)."""

from __future__ import annotations

from pipeline.metrics.classes import NYU40, ClassList, scannet_classes, scene_classes
from pipeline.metrics.lerf2d import Lerf2DSummary, Query2DResult, evaluate_frame_2d, evaluate_query_2d
from pipeline.metrics.lerf2d import summarize as summarize_2d
from pipeline.metrics.lerf3d import Lerf3DSummary, Query3DResult, alpha_to_mask, evaluate_query_3d, iou_3d
from pipeline.metrics.lerf3d import summarize as summarize_3d
from pipeline.metrics.points import PointMetrics, ignore_points, low_opacity, point_metrics, predict_by_cosine

__all__ = [
    "NYU40", "ClassList", "scannet_classes", "scene_classes",
    "Lerf2DSummary", "Query2DResult", "evaluate_frame_2d", "evaluate_query_2d", "summarize_2d",
    "Lerf3DSummary", "Query3DResult", "alpha_to_mask", "evaluate_query_3d", "iou_3d", "summarize_3d",
    "PointMetrics", "ignore_points", "low_opacity", "point_metrics", "predict_by_cosine",
]
