"""Structured language codebook: cosine k-means for every k in [k_min, k_max], N_c by silhouette -> codebook.zarr."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.atomic import write_csv
from pipeline.core.context import StageContext
from pipeline.core.errors import ParamError
from pipeline.core.progress import log
from pipeline.core.schemas import CODEBOOK, FEATURES
from pipeline.core.store import open_store, write_store
from pipeline.preprocess.codebook import build_codebook, check_search

NAME = "codebook"
NAMESPACES = ("codebook",)


@dataclass(frozen=True)
class CodebookConfig:
    k_min: int = 8
    k_max: int = 64
    n_init: int = 4
    max_iter: int = 100
    silhouette_sample: int = 10000

    def validate(self) -> None:
        """Run when params.yaml is read (make_context), so a bad k range fails before features.zarr is opened."""
        check_search(self.k_min, self.k_max, self.silhouette_sample, self.n_init)


def run(ctx: StageContext) -> None:
    cfg = ctx.get("codebook", CodebookConfig)
    feats = open_store(ctx.paths.store("features"), FEATURES)
    try:
        res = build_codebook(feats["features"], cfg.k_min, cfg.k_max, n_init=cfg.n_init, max_iter=cfg.max_iter,
                             silhouette_sample=cfg.silhouette_sample, seed=ctx.base.seed, device=ctx.device)
    except ParamError as e:  # a setting the data cannot satisfy (k_max > rows): name the file as well
        raise ParamError(f"{ctx.params.path.name}: {e}") from None
    write_store(ctx.paths.store("codebook"), CODEBOOK,
                {"ks": res.ks.astype(np.int32), "silhouette": res.silhouettes.astype(np.float32),
                 "centroids": res.centroids, "assignments": res.assignments.astype(np.int32)},
                stage=NAME, params=ctx.resolved(codebook=cfg),
                attrs={"scene": ctx.paths.scene, "n_codes": int(res.n_clusters)})
    write_csv(ctx.paths.plot("codebook_silhouette.csv"), ["k", "silhouette"],
              ([int(k), "" if not np.isfinite(s) else f"{float(s):.6f}"] for k, s in zip(res.ks, res.silhouettes)))
    log(f"[codebook] N_c = {res.n_clusters} (best silhouette over k in [{cfg.k_min}, {cfg.k_max}])")
