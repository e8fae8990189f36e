"""CPU/GPU parity: run one scene's `dvc repro` commands without dvc and compare its metrics with the committed run.

The GPU machine has no dvc, so this script does what `dvc repro` would do for one scene: it expands dvc.yaml's
`foreach` stages for the scene (`${key}` = the scene, `${item}` = its params.yaml entry), checks that the stage
order in dvc.yaml is a dependency order (every dep that another stage outputs comes from an earlier stage: the
order is verified, not assumed), and runs each `cmd` with the cwd a fresh root holding copies of params.yaml and
dvc.yaml, exactly as dvc runs it from the repo root. The project's console script (`opengaff`, from
pyproject.toml) is run as this interpreter calling its entry point with the repo first on PYTHONPATH, so a
machine without the package installed runs the same code. Then every `metrics:` output of the stages that ran is
compared with the same file in the repo (the CPU run of record, `dvc repro` on CPU with the same params and seed).

Tolerances (absolute, |this run - reference| <= tol; a key missing from this run or not finite fails):

    psnr                  2.0 dB
    ssim                  0.04
    ld_cos*               0.03
    acc_25                0.25
    acc_50                0.30
    miou, accuracy, loc_acc, macc, oacc    0.10

Why these: a backend may not differ from the CPU run by more than the CPU run differs from itself under another
seed. Measured on the demo scene on CPU, seeds 0, 1, 2 (`--seed`, bench/results/2026-12-13-cpu-seed-spread/), the
largest pairwise differences were: psnr 1.48 dB, ssim 0.024, ld_cos* 0.0065, 2D mIoU 0.015, loc_acc 0.042, 3D
mIoU 0.060, acc_25 0.17, acc_50 0.21 (24 queries: steps of 1/24), points mIoU 0.039, mAcc 0.049, oAcc 0.015. Each
tolerance is about 1.4x its spread, or 0.10 where that is larger.

`per_class` subtrees and counts (n_views, n_pairs, n_valid, n_hits, level_counts, ...) are not compared;
n_gaussians is reported as information. A number with no stated tolerance is listed but not judged. The exit
status is 1 when any metric is out of tolerance or missing, 3 when a command fails (the JSON is written both
times). On CPU (one torch thread) a run repeats itself bit for bit, so a CPU run of the commit that made the
reference should give differences of 0; small non-zero ones on CPU point to code changed since (dvc.lock).

    python -m bench.parity [--scene demo] [--root DIR] [--out DIR] [--stages synth,import,...]
    python -m bench.parity --smoke   # CPU, ~1 min: the same commands, a few iterations; checks keys, not values

`--smoke` shrinks the scene profile's iteration counts (stage1, stage2, codebook) in the copied params.yaml,
so the values cannot match the reference: it checks that every compared key is produced and finite. (On a
2-core CPU it takes about a minute, two thirds of it the ten interpreters starting and importing torch.)
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # `python bench/parity.py` as well as `python -m bench.parity`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import yaml

from bench.common import DEFAULT_OUT, ROOT, Report

# leaf-name pattern -> absolute tolerance (first match wins)
TOLERANCES: tuple[tuple[str, float], ...] = (  # from the measured seed-to-seed spread (module docstring)
    ("psnr", 2.0), ("ssim", 0.04), ("ld_cos*", 0.03), ("acc_25", 0.25), ("acc_50", 0.30),
    *((k, 0.10) for k in ("miou", "accuracy", "loc_acc", "macc", "oacc")),
)
INFO = ("n_gaussians",)  # reported, not judged (densification may legitimately differ)
# the scene profile's overrides in --smoke: a few iterations of every trained stage
SMOKE_PROFILE = {
    "codebook": {"n_init": 1, "max_iter": 10},
    "stage1": {"schedule": {"iterations": 10, "feature_start": 5, "log_every": 5, "ckpt_every": 0}},
    "stage2": {"iterations": 10, "n_pixels": 256, "pool_per_view": 512, "log_every": 10, "ckpt_every": 10},
}


# ------------------------------------------------------------------------------------------ the commands
@dataclass(frozen=True)
class Command:
    stage: str
    cmd: str  # as dvc.yaml writes it, substituted
    deps: tuple[str, ...]
    outs: tuple[str, ...]  # outs + metrics + plots
    metrics: tuple[str, ...]
    wdir: str = "."


def _paths(entries: list | None) -> tuple[str, ...]:
    """dvc.yaml out lists hold plain paths or {path: options}."""
    return tuple(p for e in entries or [] for p in ([e] if isinstance(e, str) else e))


def _subst(x: Any, key: str, item: Any, params: dict) -> Any:
    """dvc's `${key}`, `${item}`, `${item.a.b}` and `${params.path}` interpolation, recursively."""
    if isinstance(x, dict):
        return {_subst(k, key, item, params): _subst(v, key, item, params) for k, v in x.items()}
    if isinstance(x, list):
        return [_subst(v, key, item, params) for v in x]
    if not isinstance(x, str):
        return x

    def look(m: re.Match) -> str:
        name, *rest = m.group(1).split(".")
        v = {"key": key, "item": item}[name] if name in ("key", "item") else params[name]
        for r in rest:
            v = v[r]
        if isinstance(v, (dict, list)):
            raise ValueError(f"dvc.yaml: {m.group(0)} is not a scalar here")
        return str(v)

    return re.sub(r"\$\{\s*([\w.]+)\s*\}", look, x)


def commands(dvc: dict, params: dict, scene: str) -> tuple[list[Command], list[str]]:
    """-> (the scene's commands in dvc.yaml's stage order, stages whose foreach lacks the scene). Raises
    ValueError when a stage depends on an output of a later stage (then dvc.yaml's order is not a run order)."""
    cmds, skipped = [], []
    for name, st in dvc["stages"].items():
        if "foreach" in st:
            fe = st["foreach"]
            if isinstance(fe, str):  # ${var} from params.yaml
                fe = params[re.fullmatch(r"\$\{\s*([\w.]+)\s*\}", fe).group(1)]
            items = fe if isinstance(fe, dict) else {str(i): v for i, v in enumerate(fe)}
            if scene not in items:
                skipped.append(name)
                continue
            do = _subst(st["do"], scene, items[scene], params)
        else:
            do = _subst(st, scene, None, params)
        cmd = do["cmd"] if isinstance(do["cmd"], str) else " && ".join(do["cmd"])
        cmds.append(Command(name, cmd, tuple(do.get("deps", [])),
                            _paths(do.get("outs")) + _paths(do.get("metrics")) + _paths(do.get("plots")),
                            _paths(do.get("metrics")), do.get("wdir", ".")))
    _check_order(cmds)
    return cmds, skipped


def _check_order(cmds: list[Command]) -> None:
    def within(a: str, b: str) -> bool:
        a, b = a.rstrip("/"), b.rstrip("/")
        return a == b or a.startswith(b + "/") or b.startswith(a + "/")

    for i, c in enumerate(cmds):
        for dep in c.deps:
            for other in cmds[i:]:  # itself included: a stage cannot consume its own output either
                if any(within(dep, o) for o in other.outs):
                    raise ValueError(f"dvc.yaml: stage {c.stage} depends on {dep}, an output of the later stage "
                                     f"{other.stage}: the file order is not a run order")


def argv_of(cmd: str, scripts: dict[str, str]) -> list[str]:
    """A dvc cmd -> argv; a project console script becomes this interpreter calling its entry point (no install
    needed, and the repo on PYTHONPATH is the code that runs)."""
    argv = shlex.split(cmd)
    if argv and argv[0] in scripts:
        mod, fn = scripts[argv[0]].split(":")
        argv = [sys.executable, "-c", f"import sys; sys.argv[0] = {argv[0]!r}; from {mod} import {fn}; {fn}()",
                *argv[1:]]
    return argv


# ------------------------------------------------------------------------------------------ the comparison
@dataclass(frozen=True)
class Row:
    key: str
    reference: float | None
    result: float | None
    diff: float | None
    tol: float | None
    ok: bool | None  # None: information, not judged
    note: str = ""


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.update(flatten(v, key + ".") if isinstance(v, dict) else {key: v})
    return out


def tolerance(key: str) -> float | str | None:
    """-> the tolerance, "info", "ignore" (per_class subtrees, counts) or None (a number without a stated one)."""
    parts = key.split(".")
    leaf = parts[-1]
    if "per_class" in parts:
        return "ignore"
    if leaf in INFO:
        return "info"
    for pat, tol in TOLERANCES:
        if fnmatch.fnmatchcase(leaf, pat):
            return tol
    if leaf.startswith("n_") or leaf.endswith("_counts"):
        return "ignore"
    return None


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def compare(reference: dict, result: dict, values: bool = True) -> list[Row]:
    """One row per compared key of the two metrics documents (reference keys first). A scored key missing from
    `result` or not finite there fails; one missing from the reference is listed, not judged. values=False
    checks presence and finiteness only (the --smoke run, whose params differ from the reference's)."""
    ref, res = flatten(reference), flatten(result)
    rows = []
    for key in [*ref, *(k for k in res if k not in ref)]:
        tol = tolerance(key)
        r, x = ref.get(key), res.get(key)
        if tol == "ignore" or isinstance(r if key in ref else x, (list, str, bool)):  # not a score
            continue
        rn, xn = _num(r), _num(x)
        diff = abs(xn - rn) if rn is not None and xn is not None else None
        if key not in res:
            ok, note = (None if tol == "info" else False), "missing in this run"
        elif xn is None:
            ok, note = (None if tol == "info" else False), "not a finite number"
        elif key not in ref:
            ok, note = None, "not in the reference"
        elif tol == "info" or tol is None:
            ok, note = None, ("" if tol == "info" else "no stated tolerance")
        elif not values:
            ok, note, tol = True, "present; value not compared", None
        elif diff is None:
            ok, note = False, "reference not a finite number"
        else:
            ok, note = diff <= tol, ""
        rows.append(Row(key, rn, xn, diff, tol if isinstance(tol, float) else None, ok, note))
    return rows


def parity_table(rows: list[Row]) -> str:
    f = lambda v, spec=".6g": "—" if v is None else format(v, spec)  # noqa: E731
    lines = ["| key | CPU reference | this run | abs diff | tolerance | ok |", "|---|---|---|---|---|---|"]
    for r in rows:
        ok = {True: "ok", False: "**FAIL**", None: "info"}[r.ok] + (f" ({r.note})" if r.note else "")
        lines.append(f"| {r.key} | {f(r.reference)} | {f(r.result)} | {f(r.diff, '.3g')} | {f(r.tol)} | {ok} |")
    return "\n".join(lines)


@dataclass
class ParityReport(Report):
    rows_parity: list[Row] | None = None

    def table(self) -> str:
        return super().table() + "\n\n" + parity_table(self.rows_parity or [])


# ------------------------------------------------------------------------------------------ running
# profile keys --schedule paper keeps (what the scene is, not how long it trains): <group>.<key> paths
SCENE_KEYS = {"stage1": ("appearance.frozen_points", "field.levels", "field.ld_dim"), "stage2": ()}


def _keep(section: dict, paths: tuple[str, ...]) -> dict:
    """Only the dotted `paths` of a nested profile section (a stage1 group left empty is dropped)."""
    out: dict = {}
    for path in paths:
        *groups, key = path.split(".")
        src, dst = section, out
        for g in groups:
            src = src.get(g) or {}
        if key in src:
            for g in groups:
                dst = dst.setdefault(g, {})
            dst[key] = src[key]
    return out


def prepare_root(root: Path, params: dict, scene: str, smoke: bool, seed: int | None = None,
                 schedule: str | None = None) -> None:
    """params.yaml and dvc.yaml into the fresh root; in --smoke, params.yaml with SMOKE_PROFILE applied; with
    `seed`, base.seed (and the profile's, if it sets one) replaced -- a run of another seed measures the
    run-to-run spread the tolerances must allow for; with schedule "paper", the profile's stage1/stage2
    overrides dropped but for SCENE_KEYS (the paper's 30k + 10k iterations, the scene's own backends)."""
    from pipeline.core.params import deep_merge

    root.mkdir(parents=True, exist_ok=True)
    shutil.copy2(ROOT / "dvc.yaml", root / "dvc.yaml")
    if not smoke and seed is None and schedule is None:
        shutil.copy2(ROOT / "params.yaml", root / "params.yaml")
        return
    prof = params["profiles"][params["scenes"][scene]]
    if schedule == "paper":
        for ns, keep in SCENE_KEYS.items():
            prof[ns] = _keep(prof.get(ns) or {}, keep)
    if smoke:
        for ns, over in SMOKE_PROFILE.items():
            prof[ns] = deep_merge(prof.get(ns) or {}, over)
    if seed is not None:
        params["base"]["seed"] = int(seed)
        if "seed" in (prof.get("base") or {}):
            prof["base"]["seed"] = int(seed)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))


def run_command(argv: list[str], cwd: Path, log, env: dict) -> tuple[int, float]:
    """Run, copying its output line by line to stdout and the log -> (exit status, wall seconds)."""
    t0 = time.perf_counter()
    with subprocess.Popen(argv, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          bufsize=1) as p:
        for line in p.stdout:
            sys.stdout.write(line)
            log.write(line)
            log.flush()
    return p.returncode, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="demo", help="a key of params.yaml scenes: (default demo)")
    p.add_argument("--root", type=Path, default=None, help="fresh project root for the run (default: a new temp "
                   "dir under bench/out/parity/<scene>/); must be empty unless --stages is given")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder for parity.json and the log")
    p.add_argument("--stages", default=None, help="comma-separated subset of dvc.yaml's stages (run in dvc.yaml "
                   "order; default all)")
    p.add_argument("--seed", type=int, default=None, help="replace base.seed (the reference used params.yaml's): "
                   "measures the seed-to-seed spread the tolerances must cover")
    p.add_argument("--smoke", action="store_true", help="a few iterations per trained stage (CPU, ~1 min); "
                   "checks that every metric is produced, not its value")
    p.add_argument("--schedule", choices=("profile", "paper"), default="profile", help="paper: train the scene "
                   "with the paper's stage-1/stage-2 schedule instead of its profile's (e.g. the demo's CPU one), "
                   "to measure how far the short schedule is from the long one")
    args = p.parse_args(argv)
    argv = list(argv if argv is not None else sys.argv[1:])

    dvc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    if args.scene not in params.get("scenes", {}):
        raise SystemExit(f"parity: scene {args.scene!r} is not in params.yaml scenes: {list(params['scenes'])}")
    cmds, skipped = commands(dvc, params, args.scene)
    if args.stages:
        want = {s.strip() for s in args.stages.split(",") if s.strip()}
        if want - {c.stage for c in cmds}:
            raise SystemExit(f"parity: unknown stage(s) {sorted(want - {c.stage for c in cmds})} for "
                             f"{args.scene}; dvc.yaml has {[c.stage for c in cmds]}")
        cmds = [c for c in cmds if c.stage in want]
    if args.root is None:
        (ROOT / "bench" / "out" / "parity" / args.scene).mkdir(parents=True, exist_ok=True)
        root = Path(tempfile.mkdtemp(prefix="run-", dir=ROOT / "bench" / "out" / "parity" / args.scene))
    else:
        root = args.root.resolve()
        if root.exists() and any(root.iterdir()) and not args.stages:
            raise SystemExit(f"parity: --root {root} is not empty (a full run needs a fresh root)")
    prepare_root(root, params, args.scene, args.smoke, args.seed, None if args.schedule == "profile" else "paper")
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"].get("scripts", {})

    from pipeline.core.context import configure_threads
    from pipeline.core.params import ParamsFile, resolve_device

    configure_threads()  # the stages' torch thread count (OPENGAFF_THREADS, default 1), so the record shows it

    pf = ParamsFile.load(root / "params.yaml")
    device = resolve_device(pf.base(pf.profile_of(args.scene)).device)  # what the stages will use
    rep = ParityReport("parity", device, argv, {
        "scene": args.scene, "profile": params["scenes"][args.scene], "smoke": args.smoke, "root": str(root),
        "seed": args.seed, "schedule": args.schedule,
        "commands": [c.cmd for c in cmds], "skipped_stages": skipped,
        "tolerances": dict(TOLERANCES), "OPENGAFF_THREADS": os.environ.get("OPENGAFF_THREADS")})
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]),
               PYTHONUNBUFFERED="1", OPENGAFF_PLAIN_PROGRESS="1", HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    args.out.mkdir(parents=True, exist_ok=True)
    log_path = args.out / f"parity_{args.scene}.log"
    failed = None
    with log_path.open("w") as log:
        for i, c in enumerate(cmds, 1):
            head = f"=== [{i}/{len(cmds)}] {c.stage}: {c.cmd}   (cwd {root / c.wdir})\n"
            sys.stdout.write(head)
            log.write(head)
            rc, secs = run_command(argv_of(c.cmd, scripts), root / c.wdir, log, env)
            rep.add(f"{c.stage}_s", c.cmd, secs, "s", note="" if rc == 0 else f"FAILED rc={rc}")
            if rc != 0:
                failed = {"stage": c.stage, "cmd": c.cmd, "rc": rc, "log": str(log_path)}
                break
    rows: list[Row] = []
    if failed is None:
        for c in cmds:
            for m in c.metrics:
                ref_path, res_path = ROOT / c.wdir / m, root / c.wdir / m
                if not ref_path.is_file():
                    rows.append(Row(m, None, None, None, None, False, "no committed reference file"))
                    continue
                res = json.loads(res_path.read_text()) if res_path.is_file() else {}
                rows += [replace(r, key=f"{Path(m).name}:{r.key}")
                         for r in compare(json.loads(ref_path.read_text()), res, values=not args.smoke)]
    rep.rows_parity = rows
    ok = failed is None and all(r.ok is not False for r in rows)
    rep.results.update(parity=[asdict(r) for r in rows], failed_command=failed, ok=ok,
                       compared=sum(r.ok is not None for r in rows), out_of_tolerance=[r.key for r in rows
                                                                                      if r.ok is False])
    doc = rep.finish(args.out)
    if failed is not None:
        print(f"\nparity: command {failed['cmd']!r} (stage {failed['stage']}) failed with exit status "
              f"{failed['rc']}; its output is in {log_path}", file=sys.stderr)
        sys.exit(3)
    if not rows:
        print("\nparity: none of the stages run writes metrics; nothing compared")
    print(f"\nparity: {'OK' if ok else 'FAILED'}: {doc['results']['compared']} metrics compared, "
          f"{len(doc['results']['out_of_tolerance'])} out of tolerance or missing")
    if not ok:
        sys.exit(1)
    return doc


if __name__ == "__main__":
    main()
