"""dvc.yaml agrees with the code: each stage declares exactly the params keys it reads, its own module, the library
modules it imports, and the store paths pipeline/core/paths.py computes."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest
import yaml

from pipeline.cli import STAGE_MODULES
from pipeline.core.paths import ScenePaths

ROOT = Path(__file__).resolve().parents[1]
# infrastructure every command uses (argument parsing, errors, logging, how files are put in place); not stage
# logic: pipeline/core/atomic.py decides how an output is renamed into place, never a byte of it
INFRA = {"pipeline/__init__.py", "pipeline/cli.py", "pipeline/core/__init__.py", "pipeline/core/context.py",
         "pipeline/core/params.py", "pipeline/core/errors.py", "pipeline/core/progress.py", "pipeline/core/paths.py",
         "pipeline/core/atomic.py"}


def _dvc() -> dict:
    return yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]


def _imports(path: Path) -> set[str]:
    """pipeline.* modules imported anywhere in a file (function-level imports included)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("pipeline"):
            out.add(node.module)
            for a in node.names:
                out.add(f"{node.module}.{a.name}")
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("pipeline"))
    return out


def _module_file(mod: str) -> Path | None:
    p = ROOT / Path(*mod.split("."))
    if (p / "__init__.py").is_file():
        return p / "__init__.py"
    if p.with_suffix(".py").is_file():
        return p.with_suffix(".py")
    return None


def _docstring_only(f: Path) -> bool:
    """A package __init__ holding only its docstring runs no code, so it is nobody's dependency."""
    body = ast.parse(f.read_text()).body
    return len(body) == 1 and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)


def _parents(mf: Path) -> list[Path]:
    """The package __init__ files Python runs before a module (pipeline/a/b.py runs pipeline/a/__init__.py)."""
    out, d = [], mf.parent
    while d != ROOT and (d / "__init__.py").is_file():
        if d / "__init__.py" != mf:
            out.append(d / "__init__.py")
        d = d.parent
    return out


def _closure(start: Path) -> set[str]:
    """Every library file importing `start` runs: its pipeline.* imports, their imports, and their packages."""
    seen, todo = set(), [start]
    while todo:
        f = todo.pop()
        for mod in _imports(f):
            mf = _module_file(mod)
            if mf is None:
                continue
            for g in [mf, *_parents(mf)]:
                if g.name == "__init__.py" and _docstring_only(g):
                    continue
                rel = str(g.relative_to(ROOT))
                if rel not in seen:
                    seen.add(rel)
                    todo.append(g)
    return seen


def library_deps(closure: set[str]) -> list[str]:
    """The shortest dvc.yaml deps naming exactly `closure`: a folder when every .py file under it is used, else the
    files (what tests/test_dvc_graph.py accepts, and how dvc.yaml is written)."""
    files = {f for f in closure if f not in INFRA}
    out: list[str] = []

    def walk(d: Path) -> None:
        py = {str(q.relative_to(ROOT)) for q in d.rglob("*.py") if not _docstring_only(q)}
        if py and py <= files and d != ROOT / "pipeline":
            out.append(str(d.relative_to(ROOT)))
            return
        for q in sorted(d.iterdir()):
            rel = str(q.relative_to(ROOT))
            if q.is_dir() and q.name != "__pycache__":
                walk(q)
            elif rel in files:
                out.append(rel)

    walk(ROOT / "pipeline")
    return out


def _stage_modules():
    for m in STAGE_MODULES:
        yield m, importlib.import_module(f"stages.{m}")


@pytest.mark.parametrize("modname, mod", list(_stage_modules()))
def test_params_declared_match_what_the_stage_reads(modname, mod):
    stage = _dvc()[mod.NAME]["do"]
    if modname == "synth":
        assert stage["params"] == ["synth.${key}"]
        return
    want = ["base", *mod.NAMESPACES, "profiles.${item}.base", *[f"profiles.${{item}}.{ns}" for ns in mod.NAMESPACES]]
    assert sorted(stage["params"]) == sorted(want)
    assert stage["cmd"] == f"opengaff {mod.NAME} ${{key}}" + ("" if modname == "synth" else " --profile ${item}")


@pytest.mark.parametrize("modname, mod", list(_stage_modules()))
def test_deps_are_exactly_own_module_and_library_imports(modname, mod):
    """Editing a library file reruns exactly the stages that import it: no stage misses a file it runs, and no
    stage names a file (or a folder with a file) it never imports."""
    deps = _dvc()[mod.NAME]["do"]["deps"]
    own = f"stages/{modname}.py"
    assert own in deps
    used = _closure(ROOT / own) - INFRA
    uncovered = sorted(u for u in used if not any(u == d or u.startswith(d.rstrip("/") + "/") for d in deps))
    assert uncovered == [], (f"{mod.NAME}: library modules imported but not declared as deps: {uncovered} "
                             "(python -m tests.test_dvc_graph --write adds them)")
    declared = [d for d in deps if d.startswith("pipeline")]
    extra = []
    for d in declared:
        p = ROOT / d
        named = {str(q.relative_to(ROOT)) for q in p.rglob("*.py") if not _docstring_only(q)} if p.is_dir() else {d}
        extra += sorted(named - used)
    assert extra == [], (f"{mod.NAME}: deps name library files the stage never imports: {extra} "
                         "(python -m tests.test_dvc_graph --write rewrites them)")
    assert sorted(declared) == sorted(library_deps(used)), f"{mod.NAME}: write its deps as {library_deps(used)} (python -m tests.test_dvc_graph --write does)"


def test_closure_follows_packages_and_stops_at_what_is_imported(tmp_path):
    """The closure is what Python runs: a submodule's package __init__ is in it, a sibling module is not."""
    used = _closure(ROOT / "stages" / "pca.py")
    assert "pipeline/preprocess/pca.py" in used and "pipeline/render/__init__.py" in _closure(
        ROOT / "pipeline" / "render" / "scene.py")  # a package that runs code is a dep of its modules' users
    assert "pipeline/preprocess/codebook.py" not in used and "pipeline/train/stage1.py" not in used


def test_no_import_cycle_between_cli_and_stages():
    """The CLI registers commands by name (imported when run); no stage or library module imports the CLI."""
    for f in [*ROOT.glob("stages/*.py"), *(ROOT / "pipeline").rglob("*.py")]:
        if f.name != "cli.py":
            assert not any(m == "pipeline.cli" or m.startswith("pipeline.cli.") for m in _imports(f)), f


def test_rendering_and_querying_import_no_training_code():
    """Loading and rendering a trained scene, answering and scoring it never import the trainer."""
    for room in ("render", "models", "query", "metrics", "scene", "preprocess", "core"):
        for f in (ROOT / "pipeline" / room).rglob("*.py"):
            if f == ROOT / "pipeline" / "metrics" / "study.py":  # queues training experiments: reads the training
                continue  # configs' ablation switches (never run by a stage, never renders or answers)
            train = sorted(u for u in _closure(f) if u.startswith("pipeline/train/"))
            assert train == [], f"{f.relative_to(ROOT)} imports training code: {train}"


def test_outs_are_the_paths_the_code_writes():
    stages = _dvc()
    p = ScenePaths(Path("."), "${key}")
    for name, store in [("import", "views"), ("segment", "masks"), ("embed", "features"), ("pca", "pca"),
                        ("codebook", "codebook"), ("stage1", "stage1"), ("stage2", "stage2"), ("query", "query")]:
        assert str(p.store(store)) in stages[name]["do"]["outs"], name
    metrics = [list(m)[0] for m in stages["metrics"]["do"]["metrics"]]
    assert str(p.metrics()) in metrics
    assert str(p.metrics("stage1")) in [list(m)[0] for m in stages["stage1"]["do"]["metrics"]]


def write_deps(path: Path = ROOT / "dvc.yaml") -> list[str]:
    """Rewrite every stage's library deps in dvc.yaml as its import closure (`library_deps`), keeping its data deps,
    its own module and every comment; -> the stages whose deps changed. For after adding or removing an import."""
    lines, out, changed, stage = path.read_text().split("\n"), [], [], None
    i = 0
    while i < len(lines):
        ln = lines[i]
        if ln.startswith("  ") and not ln.startswith("   ") and ln.rstrip().endswith(":"):
            stage = ln.strip()[:-1]
        if ln.strip() != "deps:" or stage is None:
            out.append(ln)
            i += 1
            continue
        out.append(ln)
        i += 1
        items = []
        while i < len(lines) and lines[i].strip().startswith("- "):
            items.append(lines[i])
            i += 1
        indent = items[0][: len(items[0]) - len(items[0].lstrip())]
        own = next(x.strip()[2:] for x in items if x.strip()[2:].startswith("stages/"))
        keep = [x for x in items if not x.strip()[2:].startswith("pipeline")]
        new = keep + [f"{indent}- {d}" for d in library_deps(_closure(ROOT / own) - INFRA)]
        changed += [stage] if new != items else []
        out += new
    path.write_text("\n".join(out))
    return changed


if __name__ == "__main__":
    import sys

    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python -m tests.test_dvc_graph --write   (rewrites dvc.yaml's library deps)")
    print("deps rewritten:", ", ".join(write_deps()) or "none")


def test_write_deps_restores_a_stage_whose_deps_went_stale(tmp_path):
    """The fixer the failing test points to: a dropped and a stray library dep are put right, nothing else moves."""
    text = (ROOT / "dvc.yaml").read_text()
    broken = text.replace("        - pipeline/preprocess/pca.py\n", "", 1)  # the pca stage's module
    broken = broken.replace("        - stages/synth.py\n", "        - stages/synth.py\n        - pipeline/train/losses.py\n", 1)
    assert broken != text
    f = tmp_path / "dvc.yaml"
    f.write_text(broken)
    changed = write_deps(f)
    assert f.read_text() == text  # byte for byte: comments, data deps and order kept
    assert changed == ["synth", "pca"]  # exactly the two stages that were broken
    assert write_deps(f) == []  # a second pass changes nothing
