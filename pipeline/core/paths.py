"""Where every input and artifact of a scene lives — written once, here (dvc.yaml repeats it; a test compares)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

STORES = ("views", "masks", "features", "pca", "codebook", "stage1", "stage2", "query")


@dataclass(frozen=True)
class ScenePaths:
    root: Path
    scene: str

    @property
    def scene_dir(self) -> Path:
        return self.root / "data" / "scenes" / self.scene

    @property
    def artifacts(self) -> Path:
        return self.root / "data" / "artifacts" / self.scene

    def store(self, name: str) -> Path:
        """`data/artifacts/<scene>/<name>.zarr`."""
        assert name in STORES, name
        return self.artifacts / f"{name}.zarr"

    @property
    def check(self) -> Path:
        """The pre-flight report `opengaff check` writes (the graph's first stage; import depends on it)."""
        return self.artifacts / "check.json"

    def plot(self, name: str) -> Path:
        """Small CSV/JSON files `dvc plots` reads: `data/artifacts/<scene>/plots/<name>`."""
        return self.artifacts / "plots" / name

    @property
    def pictures(self) -> Path:
        """PNG pictures people look at (eval panels, codebook figures)."""
        return self.artifacts / "pictures"

    def metrics(self, stage: str | None = None) -> Path:
        """`data/metrics/<scene>.json` (benchmark metrics) or `data/metrics/<scene>.<stage>.json`."""
        name = f"{self.scene}.json" if stage is None else f"{self.scene}.{stage}.json"
        return self.root / "data" / "metrics" / name

    def checkpoints(self, stage: str) -> Path:
        """Resume state of long stages; not a DVC output (git- and dvc-ignored), removed when the stage commits."""
        return self.root / "data" / "checkpoints" / self.scene / stage
