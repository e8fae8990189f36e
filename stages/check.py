"""Pre-flight check of a scene before any stage runs: layout, cameras, labels, checkpoints; one line each."""

from __future__ import annotations

import json
import os

from pipeline.core.context import StageContext
from pipeline.core.errors import InputError
from pipeline.core.progress import log
from pipeline.preprocess.embedding import EmbedConfig
from pipeline.preprocess.segmentation import SegmentConfig
from pipeline.scene.lerf import ImportConfig
from pipeline.scene.preflight import preflight

NAME = "check"
NAMESPACES = ("import", "segment", "embed")


def run(ctx: StageContext) -> None:
    checks = preflight(ctx.paths.scene_dir, ctx.get("import", ImportConfig), ctx.get("segment", SegmentConfig),
                       ctx.get("embed", EmbedConfig))
    for c in checks:
        log(f"[check] {c}")
    out = ctx.paths.check
    bad = [c for c in checks if not c.ok]
    if bad:
        out.unlink(missing_ok=True)  # a stale "all ok" report must not let import run
        raise InputError(f"pre-flight: {len(bad)} of {len(checks)} checks failed for scene {ctx.paths.scene!r}; "
                         f"first: {bad[0].name}: {bad[0].detail}")
    root = f"{ctx.paths.root}{os.sep}"
    doc = {"scene": ctx.paths.scene, "profile": ctx.profile,
           "checks": [{"name": c.name, "detail": c.detail.replace(root, "")} for c in checks]}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, out)
