"""The typed boundaries between stages: one Zarr schema per artifact (names, dtypes, shape patterns).

Shape symbols: V views, H/W image size, P sparse points, L levels, M masks (= feature rows), D language dim,
d LD dim, K candidate cluster counts, C codebook size, N Gaussians.
"""

from __future__ import annotations

from pipeline.core.store import STR, Field, Schema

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
    Field("bits", "uint8", ("B",)),  # every full mask, cropped to `crop` and bit-packed (pipeline/preprocess/maskpack.py)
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

STAGE1 = Schema("stage1", 1, (
    Field("means", "float32", ("N", 3)),
    Field("quats", "float32", ("N", 4)),
    Field("scales", "float32", ("N", 3)),  # log scales
    Field("opacities", "float32", ("N",)),  # logits
    Field("sh0", "float32", ("N", 1, 3)),
    Field("shN", "float32", ("N", "S", 3)),
    Field("sem_opacities", "float32", ("N",)),  # logits of the separate semantic opacity
    # feature_source = per_gaussian ("w/o GFF"): each Gaussian's own LD features, and then no field.* arrays
    Field("ld_features", "float32", ("N", "L", "d"), optional=True),
    # summed semantic blending weight of each Gaussian on masked training pixels (which ones supervision reached)
    Field("sem_support", "float32", ("N",), optional=True),
), attrs=("scene", "levels", "scene_scale"), prefixes=("field.",))  # field.<name>: the feature field's weights

STAGE2 = Schema("stage2", 1, (
    Field("usage", "int64", ("L", "C")),  # argmax-attention counts per codebook entry, per level
), attrs=("scene", "levels", "decoders"), prefixes=("decoder.",))  # decoder.<level>.<name>: trained weights + codebook

# One row per (eval frame, label category) pair; maps at the label resolution.
QUERY = Schema("query", 2, (
    Field("frames", STR, ("E",)),
    Field("frame_view", "int32", ("E",)),
    Field("rgb", "uint8", ("E", "H", "W", 3)),
    Field("pair_frame", "int32", ("Q",)),
    Field("pair_category", STR, ("Q",)),
    Field("relevancy", "float32", ("Q", "L", "H", "W")),  # float32 through scoring (float16 ties at 1.0)
    Field("gt", "bool", ("Q", "H", "W")),
    Field("pred3d", "bool", ("Q", "H", "W")),
    Field("n_selected", "int32", ("Q",)),
    Field("level3d", "int32", ("Q",)),
    Field("max_rel3d", "float32", ("Q",)),
    Field("matched", "bool", ("Q",)),  # the no-match rule did not fire: False -> empty answers in 2D and 3D
    Field("absent_phrases", STR, ("A",)),  # the no-match probe (query.absent_phrases sharing no scene word)
    Field("absent_selected", "int32", ("A",)),
    Field("absent_matched", "bool", ("A",)),
    Field("absent_max_rel", "float32", ("A",)),
    Field("boxes", "float32", ("B", 4)),  # x1 y1 x2 y2 of every GT box, box_pair = its pair
    Field("box_pair", "int32", ("B",)),
    Field("ceiling_relevancy", "float32", ("Q", 1, "H", "W"), optional=True),  # perfect features (pipeline/ceiling)
    Field("ceiling_pred3d", "bool", ("Q", "H", "W"), optional=True),
    Field("point_xyz", "float32", ("P", 3), optional=True),
    Field("point_gt", "int32", ("P",), optional=True),  # raw label id per GT point, 0 where ignored (opacity filter)
    Field("point_pred", "int32", ("T", "P"), optional=True),  # predicted raw id per class list (attrs class_lists)
), attrs=("scene", "levels"))
