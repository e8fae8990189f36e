"""The paper's ablation study (§4 and the appendix's λ_entropy sweep) as DVC experiments, and its report.

One variant = a few parameter overrides of one settings profile (the defaults are the full method). Queue them,
run the queue, then turn `dvc exp show --json` into a Markdown table and a bar chart:

    opengaff study queue --profile demo           # prints the `dvc exp run --queue ...` commands
    opengaff study queue --profile demo --run     # ... and runs them (queues only; nothing trains yet)
    opengaff study queue --only wo-ld,wo-gff      # only these variants (or --only wo-ld --only wo-gff)
    dvc queue start -j 1                          # runs the queued experiments one after another
    dvc queue status                              # (wait until every one is Success/Failed)
    opengaff study report --scene demo            # runs `dvc exp show --json` itself, writes
                                                  #   data/study/ablations.md + ablations.png

`report --json FILE` reads a saved `dvc exp show --json` instead. Overrides use Hydra's `++key=value` (add or
override), because a profile usually does not list the switch yet. Each experiment reruns only the stages whose
params changed (stage 1 and downstream, or stage 2 and downstream); the other scenes' stages are unchanged and
come from the cache. `-j 1` because the stages already use every core (CPU) or the one GPU.

Library part (no params.yaml): VARIANTS, queue_commands(), rows_from_exp_show(), markdown_table(), write_report();
`queue()` and `report()` are the bodies of the two commands (registered in pipeline/cli.py).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shlex
import subprocess
import sys
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.errors import InputError, ParamError


@dataclass(frozen=True)
class Variant:
    name: str  # the DVC experiment name (a valid git ref component)
    label: str  # what the paper calls it
    overrides: Mapping[str, object]  # "<namespace>.<key path>" -> value, applied to profiles.<profile>.<namespace>


def variants_of(cls: type, path: str) -> list[Variant]:
    """The variants declared on a config's fields (`pipeline.core.params.study` metadata), nested groups included,
    in field order; `path` is the params namespace of `cls` (e.g. "stage1")."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        for name, label, value in f.metadata.get("study", ()):
            out.append(Variant(name, label, {f"{path}.{f.name}": value}))
        if dataclasses.is_dataclass(hints[f.name]):
            out += variants_of(hints[f.name], f"{path}.{f.name}")
    return out


def _variants() -> tuple[Variant, ...]:
    from pipeline.train.stage1_config import Stage1Config
    from pipeline.train.stage2 import Stage2Config

    return (Variant("full", "Full method (λ_entropy 0.001)", {}),  # λ_entropy = 0.001 is the default
            *variants_of(Stage1Config, "stage1"), *variants_of(Stage2Config, "stage2"))


VARIANTS: tuple[Variant, ...] = _variants()


def _yaml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, float) else str(v)


def queue_commands(profile: str, variants: Sequence[Variant] = VARIANTS) -> list[list[str]]:
    """One `dvc exp run --queue -n NAME -S ++profiles.<profile>.<ns>.<key>=<value> ...` argv per variant."""
    out = []
    for v in variants:
        cmd = ["dvc", "exp", "run", "--queue", "-n", v.name]
        for key, val in v.overrides.items():
            cmd += ["-S", f"++profiles.{profile}.{key}={_yaml_value(val)}"]
        out.append(cmd)
    return out


@dataclass(frozen=True)
class Row:
    name: str
    label: str
    miou2d: float
    miou3d: float
    rev: str


def _metric(data: Mapping, path: str, section: str) -> float:
    try:
        v = data["metrics"][path]["data"][section]["miou"]
        return float(v) if v is not None else math.nan
    except (KeyError, TypeError):
        return math.nan


def rows_from_exp_show(exp_show: list, scene: str, variants: Sequence[Variant] = VARIANTS) -> list[Row]:
    """Rows of 2D/3D mIoU (data/metrics/<scene>.json lerf2d/lerf3d) per variant, in VARIANTS order.

    `exp_show` is the parsed `dvc exp show --json` list (DVC 3.x: baseline entries with `experiments`, each
    with `revs`). An experiment run twice under one name: the newest wins. No "full" experiment: the baseline
    commit's own metrics stand in for it. Variants never run (or failed, or without metrics) get NaN.
    """
    if not isinstance(exp_show, list):
        raise InputError("dvc exp show --json: expected a JSON list of baseline entries")
    path = f"data/metrics/{scene}.json"
    found: dict[str, tuple[str, Mapping, str]] = {}  # name -> (timestamp, data, rev)
    baseline = None
    for base in exp_show:
        if base.get("rev") == "workspace":
            continue
        if baseline is None and base.get("data"):
            baseline = base["data"]
        for exp in base.get("experiments") or []:
            for r in exp.get("revs") or []:
                name, data = r.get("name") or exp.get("name"), r.get("data") or {}
                if not name or r.get("error"):
                    continue
                ts = str(data.get("timestamp") or "")
                if name not in found or ts > found[name][0]:
                    found[name] = (ts, data, str(r.get("rev", ""))[:7])
    rows = []
    for v in variants:
        if v.name in found:
            _, data, rev = found[v.name]
        elif v.name == "full" and baseline is not None:
            data, rev = baseline, str(baseline.get("rev", ""))[:7] + " (baseline)"
        else:
            data, rev = {}, "not run"
        rows.append(Row(v.name, v.label, _metric(data, path, "lerf2d"), _metric(data, path, "lerf3d"), rev))
    return rows


def _fmt(x: float) -> str:
    return "—" if not math.isfinite(x) else f"{100 * x:.1f}"


def markdown_table(rows: Sequence[Row], scene: str) -> str:
    """The table (mIoU in %), Δ 3D vs the full method, and a closing line saying whether the full method is
    at least as good as every ablation on 3D mIoU (naming those that beat it)."""
    full = next((r for r in rows if r.name == "full"), None)
    f3 = full.miou3d if full is not None else math.nan
    lines = [f"# Ablations on `{scene}`", "",
             "| variant | experiment | 2D mIoU | 3D mIoU | Δ 3D vs full | rev |",
             "|---|---|---:|---:|---:|---|"]
    for r in rows:
        d = r.miou3d - f3 if r.name != "full" and math.isfinite(r.miou3d) and math.isfinite(f3) else math.nan
        ds = "" if r.name == "full" else ("—" if not math.isfinite(d) else f"{100 * d:+.1f}")
        lines.append(f"| {r.label} | `{r.name}` | {_fmt(r.miou2d)} | {_fmt(r.miou3d)} | {ds} | {r.rev} |")
    lines.append("")
    better = [r for r in rows if r.name != "full" and math.isfinite(r.miou3d) and math.isfinite(f3)
              and r.miou3d > f3]
    missing = [r.name for r in rows if not math.isfinite(r.miou3d)]
    if not math.isfinite(f3):
        lines.append("The full method has no 3D mIoU: nothing to compare.")
    elif better:
        lines.append("The full method is **not** the best on 3D mIoU: " + ", ".join(
            f"`{r.name}` {_fmt(r.miou3d)} > {_fmt(f3)}" for r in better) + ".")
    else:
        lines.append(f"The full method ({_fmt(f3)}) is at least as good as every ablation that ran on 3D mIoU.")
    if missing:
        lines.append("No result for: " + ", ".join(f"`{m}`" for m in missing) + ".")
    return "\n".join(lines) + "\n"


def bar_picture(rows: Sequence[Row], scene: str) -> np.ndarray:
    """2D and 3D mIoU bars (NaN drawn as 0), stacked -> uint8 [H, W, 3]."""
    from pipeline.core.viz import bar_chart

    labels = [r.name for r in rows]
    pics = [bar_chart(labels, [0.0 if not math.isfinite(getattr(r, k)) else 100 * getattr(r, k) for r in rows],
                      title=f"{scene}: {t} mIoU per variant", ylabel="mIoU (%)")
            for k, t in (("miou2d", "2D"), ("miou3d", "3D"))]
    return np.concatenate(pics, 0)


def write_report(exp_show: list, scene: str, out_dir: Path) -> tuple[Path, Path]:
    """data/study/ablations.md + ablations.png from a parsed `dvc exp show --json`."""
    from pipeline.core.atomic import write_text
    from pipeline.core.viz import save_png

    rows = rows_from_exp_show(exp_show, scene)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    md = out_dir / "ablations.md"
    write_text(md, markdown_table(rows, scene) + "\n![ablations](ablations.png)\n")  # never half-written
    png = save_png(out_dir / "ablations.png", bar_picture(rows, scene))
    return md, Path(png)


# ------------------------------------------------------------------------------- `opengaff study` (pipeline/cli.py)
def queue(profile: str = "demo", only: Sequence[str] | None = None, run: bool = False) -> None:
    """Print the `dvc exp run --queue` commands of the chosen variants (default: all); with run, run them too."""
    known = {v.name: v for v in VARIANTS}
    names = [n for item in (only or []) for n in item.split(",") if n]  # --only a --only b, or --only a,b
    bad = [n for n in names if n not in known]
    if bad:
        raise ParamError(f"--only: unknown variant {bad[0]!r} (known: {', '.join(known)})")
    chosen = [known[n] for n in names] if names else list(VARIANTS)
    for cmd in queue_commands(profile, chosen):
        print(shlex.join(cmd), flush=True)
        if run and subprocess.run(cmd).returncode != 0:  # dvc has said why on stderr
            raise InputError(f"{shlex.join(cmd[:4])} -n {cmd[5]}: failed")
    if not run:
        print("# then: dvc queue start -j 1 && opengaff study report", file=sys.stderr)


def report(scene: str = "demo", exp_show: Path | None = None, out: Path = Path("data/study")) -> None:
    """ablations.md + ablations.png from a saved `dvc exp show --json` (default: run it), and print the table."""
    if exp_show is None:
        r = subprocess.run(["dvc", "exp", "show", "--json", "--all-commits"], capture_output=True, text=True)
        if r.returncode != 0:
            raise InputError(f"dvc exp show: {(r.stderr.strip().splitlines() or ['failed'])[-1]}")
        text, where = r.stdout, "dvc exp show --json"
    else:
        text, where = exp_show.read_text(), str(exp_show)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{where}: not valid JSON ({e.msg}, line {e.lineno})") from None
    md, png = write_report(doc, scene, out)
    print(md.read_text())
    print(f"wrote {md} and {png}")
