"""pipeline.metrics.study and `opengaff study`: queue commands and the report from a canned `dvc exp show --json`
(DVC 3.67 format)."""

from __future__ import annotations

import dataclasses
import json
import math
import shlex

import numpy as np
from PIL import Image

from pipeline.core.params import study
from pipeline.metrics.study import VARIANTS, markdown_table, queue_commands, rows_from_exp_show, write_report


def _data(rev: str, ts: str | None, m2: float | None, m3: float | None, stage1: dict | None = None) -> dict:
    metrics = {} if m2 is None else {"data/metrics/demo.json": {"data": {
        "lerf2d": {"miou": m2, "loc_acc": 0.4}, "lerf3d": {"miou": m3, "acc_25": 0.3}}}}
    return {"rev": rev, "timestamp": ts, "params": {"params.yaml": {"data": {"profiles": {"demo": {
        "stage1": stage1 or {}, "stage2": {"iterations": 300}}}}}}, "metrics": metrics,
        "deps": {"stages/stage1.py": {"hash": "a621e86fdc1b0d6cf25632191250445b", "size": 283, "nfiles": None}},
        "outs": {}, "meta": {}}


def _exp(name: str, rev: str, ts: str, m2, m3, error=None) -> dict:
    return {"revs": [{"rev": rev, "name": name, "data": _data(rev, ts, m2, m3), "error": error,
                      "experiments": None}], "executor": None, "name": name}


# what `dvc exp show --json` printed in a scratch repo (shape copied; values made up)
SAMPLE = [
    {"rev": "workspace", "name": None, "data": _data("workspace", None, 0.1, 0.1), "error": None,
     "experiments": None},
    {"rev": "87121af9dd5817bfac05a4a71500f0bf31d1e919", "name": "master",
     "data": _data("87121af9dd5817bfac05a4a71500f0bf31d1e919", "2026-12-13T02:44:27", 0.42, 0.28), "error": None,
     "experiments": [
         _exp("wo-gff", "11bec2351c74ac0018be437db8780f7df269f84f", "2026-12-13T02:44:32", 0.30, 0.20),
         _exp("wo-attention", "22bec2351c74ac0018be437db8780f7df269f84f", "2026-12-13T03:00:00", 0.35, 0.31),
         _exp("wo-ld", "33bec2351c74ac0018be437db8780f7df269f84f", "2026-12-13T03:10:00", 0.25, 0.10),
         _exp("wo-ld", "44bec2351c74ac0018be437db8780f7df269f84f", "2026-12-13T03:20:00", 0.26, 0.12),  # newer
         _exp("wo-codebook", "55bec2351c74ac0018be437db8780f7df269f84f", "2026-12-13T03:30:00", None, None,
              error={"type": "ReproductionError", "msg": "failed"}),
     ]},
]


def test_queue_commands_cover_every_variant():
    cmds = queue_commands("demo")
    assert [c[c.index("-n") + 1] for c in cmds] == [v.name for v in VARIANTS]
    assert all(c[:4] == ["dvc", "exp", "run", "--queue"] for c in cmds)
    by = {c[c.index("-n") + 1]: c for c in cmds}
    assert "-S" not in by["full"]
    assert by["wo-gff"][-1] == "++profiles.demo.stage1.ablation.feature_source=per_gaussian"
    assert by["wo-sem-opacity"][-1] == "++profiles.demo.stage1.ablation.semantic_opacity=false"
    assert by["entropy-0"][-1] == "++profiles.demo.stage2.lambda_entropy=0.0"
    assert by["wo-attention"][-1] == "++profiles.demo.stage2.decoder=mlp"
    assert {"entropy-0", "entropy-0p01", "wo-ld", "wo-codebook"} <= set(by)


def test_rows_from_exp_show():
    rows = {r.name: r for r in rows_from_exp_show(SAMPLE, "demo")}
    assert [r for r in rows] == [v.name for v in VARIANTS]
    assert (rows["full"].miou2d, rows["full"].miou3d) == (0.42, 0.28)  # baseline commit, not the workspace
    assert rows["full"].rev.endswith("(baseline)")
    assert (rows["wo-gff"].miou2d, rows["wo-gff"].miou3d) == (0.30, 0.20)
    assert rows["wo-ld"].miou3d == 0.12  # the newer run of the same name
    assert math.isnan(rows["wo-codebook"].miou3d)  # failed
    assert math.isnan(rows["entropy-0"].miou3d) and rows["entropy-0"].rev == "not run"
    assert math.isnan(rows_from_exp_show(SAMPLE, "other")[0].miou3d)  # another scene's metrics file


def test_markdown_table_says_who_beats_the_full_method():
    md = markdown_table(rows_from_exp_show(SAMPLE, "demo"), "demo")
    assert "| w/o Gaussian Feature Field | `wo-gff` | 30.0 | 20.0 | -8.0 |" in md
    assert "**not** the best" in md and "`wo-attention` 31.0 > 28.0" in md
    assert "`wo-codebook`" in md.split("No result for:")[1]
    ok = [dict(SAMPLE[0]), {**SAMPLE[1], "experiments": SAMPLE[1]["experiments"][:1]}]
    assert "at least as good as every ablation" in markdown_table(rows_from_exp_show(ok, "demo"), "demo")


def test_report_writes_markdown_and_png(tmp_path, opengaff):
    md, png = write_report(SAMPLE, "demo", tmp_path / "study")
    assert md.read_text().startswith("# Ablations on `demo`") and "ablations.png" in md.read_text()
    img = np.asarray(Image.open(png))
    assert img.ndim == 3 and img.shape[0] > img.shape[1] / 2  # two charts stacked
    # and the command with a saved JSON
    js = tmp_path / "show.json"
    js.write_text(json.dumps(SAMPLE))
    code, out, _ = opengaff("study", "report", "--scene", "demo", "--json", str(js),
                             "--out", str(tmp_path / "cli"))
    assert code == 0 and (tmp_path / "cli" / "ablations.md").read_text() == md.read_text()
    assert out.startswith("# Ablations on `demo`") and "wrote " in out
    js.write_text("{")
    code, _, err = opengaff("study", "report", "--json", str(js), "--out", str(tmp_path / "bad"))
    assert code == 1 and err.splitlines() == [f"opengaff: error: {js}: not valid JSON "
                                              "(Expecting property name enclosed in double quotes, line 1)"]


def test_queue_command_prints_the_chosen_variants(opengaff):
    code, out, err = opengaff("study", "queue", "--profile", "paper", "--only", "wo-ld,wo-gff",
                               "--only", "full")
    by = {v.name: v for v in VARIANTS}
    assert code == 0 and out.splitlines() == [
        shlex.join(c) for c in queue_commands("paper", [by["wo-ld"], by["wo-gff"], by["full"]])]
    assert out.splitlines()[2] == "dvc exp run --queue -n full"
    assert "opengaff study report" in err
    code, out, _ = opengaff("study", "queue")
    assert code == 0 and len(out.splitlines()) == len(VARIANTS)


def test_command_line_mistakes_are_one_line_and_exit_2(opengaff):
    code, out, err = opengaff("study", "queue", "--only", "nope")
    assert (code, out) == (2, "") and err.splitlines() == [
        f"opengaff: error: --only: unknown variant 'nope' (known: {', '.join(v.name for v in VARIANTS)})"]
    code, _, err = opengaff("study", "queue", "--bogus")
    assert code == 2 and err.splitlines() == ["opengaff study queue: error: No such option: --bogus"]


@dataclasses.dataclass(frozen=True)
class _Inner:  # a config group with a switch, for the variants test
    switch: bool = dataclasses.field(default=True, metadata=study(("wo-switch", "w/o switch", False)))


@dataclasses.dataclass(frozen=True)
class _Outer:
    rate: float = dataclasses.field(default=1.0, metadata=study(("r0", "rate 0", 0.0), ("r2", "rate 2", 2.0)))
    inner: _Inner = dataclasses.field(default_factory=_Inner)


def test_variants_come_from_the_configs_fields_and_name_real_settings():
    """A switch declared with `study(...)` metadata is a variant (nested groups included); every variant's path is a
    setting the params loader accepts with that value."""
    from pipeline.core.params import from_dict, to_dict
    from pipeline.metrics.study import variants_of
    from pipeline.train.stage1_config import Stage1Config
    from pipeline.train.stage2 import Stage2Config

    assert [(v.name, dict(v.overrides)) for v in variants_of(_Outer, "ns")] == [
        ("r0", {"ns.rate": 0.0}), ("r2", {"ns.rate": 2.0}), ("wo-switch", {"ns.inner.switch": False})]
    configs = {"stage1": Stage1Config, "stage2": Stage2Config}
    assert VARIANTS[0].name == "full" and not VARIANTS[0].overrides
    assert len({v.name for v in VARIANTS}) == len(VARIANTS) == 8  # the paper's seven rows + the full method
    for v in VARIANTS[1:]:
        (path, value), = v.overrides.items()
        ns, *keys = path.split(".")
        d = to_dict(configs[ns]())
        node = d
        for k in keys[:-1]:
            node = node[k]
        assert keys[-1] in node and node[keys[-1]] != value, v  # a real key, and not its default
        node[keys[-1]] = value
        got = from_dict(configs[ns], d, ns)
        for k in keys:
            got = getattr(got, k)
        assert got == value, v
