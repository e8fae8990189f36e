"""PCA 512 -> d of every mask feature (scikit-learn) -> pca.zarr: the LD codes stage 1 learns to render."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.core.context import StageContext
from pipeline.core.errors import ParamError
from pipeline.core.progress import log
from pipeline.core.schemas import FEATURES, PCA
from pipeline.core.store import open_store, write_store
from pipeline.preprocess.pca import fit_pca

NAME = "pca"
NAMESPACES = ("pca",)


@dataclass(frozen=True)
class PcaConfig:
    dim: int = 16

    def validate(self) -> None:
        if self.dim < 1:
            raise ParamError("dim: must be >= 1")


def run(ctx: StageContext) -> None:
    cfg = ctx.get("pca", PcaConfig)
    feats = open_store(ctx.paths.store("features"), FEATURES)
    try:
        res = fit_pca(feats["features"], cfg.dim)
    except ParamError as e:  # a setting the data cannot satisfy (dim > rows): name the file as well
        raise ParamError(f"{ctx.params.path.name}: {e}") from None
    write_store(ctx.paths.store("pca"), PCA, {"components": res.components, "mean": res.mean,
                                              "explained_variance_ratio": res.explained_variance_ratio,
                                              "codes": res.codes},
                stage=NAME, params=ctx.resolved(pca=cfg), attrs={"scene": ctx.paths.scene})
    log(f"[pca] {res.codes.shape[0]} rows -> d={cfg.dim}, explained variance {res.explained_variance_ratio.sum():.3f}")
