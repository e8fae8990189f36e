"""The typed boundaries between stages: one Zarr schema per artifact (names, dtypes, shape patterns).

Shape symbols: V views, H/W image size, P sparse points, L levels, M masks (= feature rows), D language dim,
d LD dim, K candidate cluster counts, C codebook size, N Gaussians.
"""

from __future__ import annotations

from pipeline.store import STR, Field, Schema

VIEWS = Schema("views", 1, (
    Field("names", STR, ("V",)),
    Field("images", "uint8", ("V", "H", "W", 3)),
    Field("K", "float32", ("V", 3, 3)),
    Field("w2c", "float32", ("V", 4, 4)),
    Field("train", "bool", ("V",)),
    Field("eval", "bool", ("V",)),
    Field("points_xyz", "float32", ("P", 3)),
    Field("points_rgb", "uint8", ("P", 3)),
    Field("point_labels", "int32", ("P",), optional=True),
), attrs=("scene", "kind"))

# Segmentation maps index each (view, level)'s own mask list; the mask table is ordered by (view, level, id),
# so the global row of a pixel is offsets[v, l] + seg[v, l, y, x]. Features and PCA codes use the same rows.
MASKS = Schema("masks", 1, (
    Field("seg", "int32", ("V", "L", "H", "W")),
    Field("offsets", "int64", ("V", "L")),
    Field("counts", "int32", ("V", "L")),
    Field("boxes", "float32", ("M", 4)),
    Field("scores", "float32", ("M",)),
    Field("view", "int32", ("M",)),
    Field("level", "int32", ("M",)),
    Field("mask", "int32", ("M",)),
    Field("object", "int32", ("M",), optional=True),
    Field("bits", "uint8", ("B",)),  # every full mask, cropped to `crop` and bit-packed (pipeline/maskpack.py)
    Field("bit_offset", "int64", ("M",)),
    Field("crop", "int32", ("M", 4)),
), attrs=("scene", "levels", "backend"))

FEATURES = Schema("features", 1, (
    Field("features", "float32", ("M", "D")),
    Field("view", "int32", ("M",)),
    Field("level", "int32", ("M",)),
    Field("mask", "int32", ("M",)),
), attrs=("scene", "levels", "backend"))

PCA = Schema("pca", 1, (
    Field("components", "float32", ("d", "D")),
    Field("mean", "float32", ("D",)),
    Field("explained_variance_ratio", "float32", ("d",)),
    Field("codes", "float32", ("M", "d")),
), attrs=("scene",))

CODEBOOK = Schema("codebook", 1, (
    Field("ks", "int32", ("K",)),
    Field("silhouette", "float32", ("K",)),
    Field("centroids", "float32", ("C", "D")),
    Field("assignments", "int32", ("M",)),
), attrs=("scene", "n_codes"))
