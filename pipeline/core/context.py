"""What a stage is given: `StageContext` (paths, the params it may read, the device) and `make_context`, which
builds one from the command line's scene/profile/params/root. Stages import this, never the CLI, so the CLI only
registers commands."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from pipeline.core.params import BaseParams, ParamsFile, check_scene_name, resolve_device
from pipeline.core.paths import ScenePaths

T = TypeVar("T")


@dataclass(frozen=True)
class StageContext:
    """What a stage is given: where things are, and the parameters it may read (and nothing else)."""

    name: str
    paths: ScenePaths
    params: ParamsFile
    profile: str
    base: BaseParams
    namespaces: tuple[str, ...]

    def get(self, namespace: str, cls: type[T]) -> T:
        if namespace.endswith(".<scene>"):  # a per-scene entry, e.g. synth.<scene>
            ns = namespace[: -len(".<scene>")]
            return self.params.scene_entry(ns, self.paths.scene, cls)
        if namespace not in self.namespaces:  # a stage reading a key dvc.yaml does not declare is a bug
            raise RuntimeError(f"stage {self.name} reads undeclared namespace {namespace}")
        return self.params.get(namespace, self.profile, cls)

    @property
    def device(self):
        return resolve_device(self.base.device)

    def resolved(self, **configs: Any) -> dict:
        """The resolved parameters recorded in the stage's output store."""
        from pipeline.core.params import to_dict

        return {"base": to_dict(self.base), **{k: to_dict(v) for k, v in configs.items()}}


def configure_threads() -> None:
    """One torch thread by default (OPENGAFF_THREADS overrides): the CPU rasterizer's small ops lose more to
    thread hand-offs than they gain (stage-1 test: 6.8 s on 1 thread vs 198 s on 2 under load), and a fixed count
    keeps CPU results bit-identical from run to run."""
    n = os.environ.get("OPENGAFF_THREADS", "1")
    if n.isdigit() and int(n) > 0:
        import torch

        torch.set_num_threads(int(n))


def make_context(name: str, namespaces: tuple[str, ...], scene: str, profile: str | None, params: Path,
                 root: Path) -> StageContext:
    check_scene_name(scene, "scene argument")  # before any path is built from it (also with --profile)
    configure_threads()
    pf = ParamsFile.load(params)
    prof = profile or pf.profile_of(scene)
    base = pf.base(prof)
    for ns in namespaces:  # reject unknown keys / wrong types of every namespace before any work starts
        if not ns.endswith(".<scene>"):
            pf.section(ns, prof)
    return StageContext(name, ScenePaths(root.resolve(), scene), pf, prof, base, namespaces)
