"""The `opengaff` command: one subcommand per stage module, all with the same scene/params options.

Every stage is `opengaff STAGE SCENE [--profile P] [--params params.yaml] [--root .]`. A user mistake (bad
parameter, missing or malformed input) prints one line and exits non-zero (2 for usage and parameter errors,
1 for bad input data); only a bug gives a traceback.
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

import typer

from pipeline.core.context import make_context
from pipeline.core.errors import OpenGaffError

# command -> (stage module, one-line help), in graph order. Stage modules are imported only when their command
# runs, so `opengaff --help` and every command start without loading torch, SAM or OpenCLIP they don't use.
STAGES: dict[str, tuple[str, str]] = {
    "synth": ("synth", "Generate a synthetic scene under data/scenes/<scene>."),
    "check": ("check", "Pre-flight: layout, camera models, label files, checkpoints; one line each."),
    "import": ("import_scene", "Import a posed image set (LERF-OVS or ScanNet layout) into views.zarr."),
    "segment": ("segment", "Multi-level masks per view (SAM + LangSplat's NMS, or the oracle) -> masks.zarr."),
    "embed": ("embed", "One unit language feature per mask (OpenCLIP crops or the oracle) -> features.zarr."),
    "pca": ("pca", "PCA 512 -> d of every mask feature -> pca.zarr."),
    "codebook": ("codebook", "Cosine k-means codebook, N_c chosen by silhouette -> codebook.zarr."),
    "stage1": ("stage1", "3DGS + Gaussian Feature Field with semantic opacity -> stage1.zarr."),
    "stage2": ("stage2", "Codebook attention per level (stage 1 frozen) -> stage2.zarr."),
    "query": ("query", "Answer the eval frames' label categories in 2D and 3D -> query.zarr."),
    "metrics": ("metrics", "LERF-OVS 2D/3D and point metrics, pictures -> data/metrics/<scene>.json."),
}
STAGE_MODULES = tuple(m for m, _ in STAGES.values())


app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  help="OpenGaFF: open-vocabulary Gaussian Feature Field pipeline (one command per stage).")

SceneArg = Annotated[str, typer.Argument(help="Scene name (a folder under data/scenes and a key of params.yaml scenes:)")]
ProfileOpt = Annotated[str | None, typer.Option("--profile", help="Settings profile (default: the scene's entry in params.yaml scenes:)")]
ParamsOpt = Annotated[Path, typer.Option("--params", help="Parameters file")]
RootOpt = Annotated[Path, typer.Option("--root", help="Project root holding data/")]


def _register(name: str, modname: str, help_text: str) -> None:
    def command(scene: SceneArg, profile: ProfileOpt = None, params: ParamsOpt = Path("params.yaml"),
                root: RootOpt = Path(".")) -> None:
        mod = importlib.import_module(f"stages.{modname}")
        ctx = make_context(mod.NAME, tuple(mod.NAMESPACES), scene, profile, params, root)
        mod.run(ctx)

    app.command(name, help=help_text)(command)


for _name, (_mod, _help) in STAGES.items():
    _register(_name, _mod, _help)


@app.command("ask")
def ask(scene: SceneArg,
        text: Annotated[str, typer.Argument(help="Free-text query, e.g. 'red apple'")],
        view: Annotated[str | None, typer.Option("--view", help="Image name or stem (default: first eval view)")] = None,
        out: Annotated[Path | None, typer.Option("--out", help="Output folder (default data/artifacts/<scene>/ask/<text>)")] = None,
        profile: ProfileOpt = None, params: ParamsOpt = Path("params.yaml"), root: RootOpt = Path(".")) -> None:
    """Query a trained scene with free text: heatmap over the rendered view, 2D/3D masks, selected Gaussians as PLY."""
    from stages import ask as mod

    mod.ask(make_context(mod.NAME, mod.NAMESPACES, scene, profile, params, root), text, view, out)


@app.command("view")
def view(scene: SceneArg,
         port: Annotated[int, typer.Option("--port", help="TCP port to serve on")] = 8080,
         host: Annotated[str, typer.Option("--host", help="Interface to bind (default: localhost only)")] = "127.0.0.1",
         profile: ProfileOpt = None, params: ParamsOpt = Path("params.yaml"), root: RootOpt = Path(".")) -> None:
    """Serve a trained scene in the browser (viser): orbit it, type a query, see the heatmap or the selection."""
    from stages import view as mod  # an unlisted scene is a ParamError: exit code 2 as well

    mod.view(make_context(mod.NAME, mod.NAMESPACES, scene, profile, params, root), host, port)


@app.command("batch")
def batch(scenes: Annotated[str | None, typer.Option("--scenes", help="Comma-separated scenes (default: every entry of params.yaml scenes:)")] = None,
          address: Annotated[str, typer.Option("--address", help="Ray cluster: auto (a running cluster), local (start one here) or HOST:PORT")] = "auto",
          gpus_per_scene: Annotated[float, typer.Option("--gpus-per-scene", help="GPUs per task of a CUDA scene")] = 1.0,
          remote: Annotated[str | None, typer.Option("--remote", help="DVC remote shared by all machines (default: the default remote)")] = None,
          git: Annotated[str | None, typer.Option("--git", help="Where workers clone the commit from (default: this repository's path)")] = None,
          cpus: Annotated[int | None, typer.Option("--cpus", help="CPUs of a --address local instance (default: all)")] = None,
          root: RootOpt = Path(".")) -> None:
    """Every scene as one Ray task in its own clone of HEAD (dvc repro --pull, dvc push --run-cache), then this
    workspace restored from the run-cache."""
    from stages import batch as mod  # pipeline/batch.py: not stage code, so not in any stage's import closure

    names = [s.strip() for s in scenes.split(",") if s.strip()] if scenes else None
    if not mod.batch(root, names, address, gpus_per_scene, remote, git, cpus):
        raise typer.Exit(1)


study = typer.Typer(no_args_is_help=True, help="The paper's ablations as DVC experiments: queue them, then report.")
app.add_typer(study, name="study")


@study.command("queue")
def study_queue(profile: Annotated[str, typer.Option("--profile", help="Settings profile the overrides apply to")] = "demo",
                only: Annotated[list[str] | None, typer.Option("--only", help="Variant names, repeated or comma-separated (default: all)")] = None,
                run: Annotated[bool, typer.Option("--run", help="Run the commands (queue the experiments)")] = False) -> None:
    """Print (or --run) the `dvc exp run --queue` command of each ablation variant."""
    from pipeline.metrics import study as mod  # not stage code: no params.yaml, no stage context

    mod.queue(profile, only, run)


@study.command("report")
def study_report(scene: Annotated[str, typer.Option("--scene", help="Scene whose metrics the table shows")] = "demo",
                 exp_show: Annotated[Path | None, typer.Option("--json", help="A saved `dvc exp show --json` (default: run it)")] = None,
                 out: Annotated[Path, typer.Option("--out", help="Output folder")] = Path("data/study")) -> None:
    """`dvc exp show --json` -> ablations.md + ablations.png (a table and a bar chart)."""
    from pipeline.metrics import study as mod

    mod.report(scene, exp_show, out)


@app.command("codebook-viz")
def codebook_viz(scene: Annotated[str, typer.Argument(help="Trained scene (reads data/artifacts/<scene>, data/scenes/<scene>/oracle)")],
                 view: Annotated[str | None, typer.Option("--view", help="Image name or stem (default: the first eval view)")] = None,
                 level: Annotated[str, typer.Option("--level", help="Trained level whose codebook is shown")] = "l",
                 k: Annotated[int, typer.Option("--k", help="Top entries shown per object")] = 2,
                 views: Annotated[Literal["eval", "all"], typer.Option("--views", help="Views the purity is computed over")] = "all",
                 out: Annotated[Path | None, typer.Option("--out", help="Output folder (default data/artifacts/<scene>/codebook)")] = None) -> None:
    """What the codebook entries attend to: per-entry heatmaps of one view and a purity table per entry."""
    from pipeline.metrics import codebook_viz as mod  # torch: imported only when the command runs

    mod.figures(scene, view, level, k, views, out)


def _shown(text: Any) -> str:
    """Printable form of a path or name that may hold undecodable bytes (surrogate escapes)."""
    return os.fsdecode(text).encode("utf-8", "backslashreplace").decode() if text is not None else "?"


def _os_error_line(e: OSError) -> str:
    cause = (e.strerror or str(e) or type(e).__name__).lower()
    where = _shown(e.filename) + (f" -> {_shown(e.filename2)}" if getattr(e, "filename2", None) else "")
    return f"{where}: {cause}" if e.filename is not None else f"{cause} ({type(e).__name__})"


def _unicode_error_line(e: UnicodeError) -> str:
    """The offending name (its undecodable bytes as \\xNN), cut to the 40 characters around the bad byte."""
    obj, start, end = getattr(e, "object", None), getattr(e, "start", 0), getattr(e, "end", 0)
    if isinstance(obj, (bytes, bytearray)):
        obj = bytes(obj[max(0, start - 40): end + 40]).decode("utf-8", "backslashreplace")
    elif isinstance(obj, str):
        obj = _shown(obj[max(0, start - 40): end + 40])
    return f"'{obj}': a name is not valid UTF-8 ({type(e).__name__}: {e.reason}); rename the file"


def main(argv: list[str] | None = None) -> None:
    """Entry point: turns user mistakes into one line and an exit code, never a traceback."""
    from typer import _click as click
    from typer.main import get_command

    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # weights are never downloaded at run time
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    cmd = get_command(app)
    try:
        rv = cmd.main(args=argv, prog_name="opengaff", standalone_mode=False)
    except click.exceptions.UsageError as e:
        where = e.ctx.command_path if e.ctx is not None else "opengaff"  # e.g. "opengaff study queue"
        print(f"{where}: error: {e.format_message().strip().splitlines()[0]}", file=sys.stderr)
        sys.exit(2)
    except click.exceptions.ClickException as e:
        print(f"opengaff: error: {e.format_message().strip().splitlines()[0]}", file=sys.stderr)
        sys.exit(e.exit_code or 1)
    except typer.Abort:
        print("opengaff: aborted", file=sys.stderr)
        sys.exit(130)
    except KeyboardInterrupt:
        print("opengaff: interrupted", file=sys.stderr)
        sys.exit(130)
    except OpenGaffError as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"opengaff: error: {msg}", file=sys.stderr)
        sys.exit(e.exit_code)
    except OSError as e:  # the file system refused (read-only folder, disk full, permissions): not a bug
        print(f"opengaff: error: {_os_error_line(e)}", file=sys.stderr)
        sys.exit(2)
    except UnicodeError as e:  # a file name that is not UTF-8 reached a text field
        print(f"opengaff: error: {_unicode_error_line(e)}", file=sys.stderr)
        sys.exit(2)
    sys.exit(rv if isinstance(rv, int) else 0)


if __name__ == "__main__":
    main()
