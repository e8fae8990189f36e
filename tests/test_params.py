from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from pipeline.core.errors import ParamError
from pipeline.core.params import ParamsFile, check, choice_names, choices, from_dict


@dataclass(frozen=True)
class Inner:
    k: int = 1


@dataclass(frozen=True)
class Cfg:
    iterations: int = 10
    lr: float = 0.1
    levels: tuple[str, ...] = ("s", "m", "l")
    flag: bool = False
    inner: Inner = Inner()

    def validate(self):
        if self.iterations < 1:
            raise ParamError("iterations: must be >= 1")


def test_types_and_conversion():
    c = from_dict(Cfg, {"iterations": 5, "lr": 1, "levels": ["m"], "inner": {"k": 3}}, "p: stage1")
    assert c == Cfg(5, 1.0, ("m",), False, Inner(3))


@pytest.mark.parametrize("data, msg", [
    ({"iteration": 5}, r"p: stage1\.iteration: unknown parameter"),
    ({"iterations": "5"}, r"p: stage1\.iterations: expected an integer, got '5'"),
    ({"iterations": 5.5}, r"stage1\.iterations: expected an integer"),
    ({"iterations": True}, r"stage1\.iterations: expected an integer"),
    ({"lr": "1e-3"}, r"stage1\.lr: expected a number.*1\.0e-3"),
    ({"levels": "s"}, r"stage1\.levels: expected a list"),
    ({"flag": 1}, r"stage1\.flag: expected true/false"),
    ({"inner": {"q": 1}}, r"stage1\.inner\.q: unknown parameter"),
    ({"iterations": 0}, r"p: stage1\.iterations: must be >= 1"),
])
def test_rejections_name_the_key(data, msg):
    with pytest.raises(ParamError, match=msg):
        from_dict(Cfg, data, "p: stage1")


def _write(tmp_path: Path, doc: dict) -> Path:
    p = tmp_path / "params.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def test_profiles_override(tmp_path):
    p = _write(tmp_path, {"scenes": {"demo": "small", "big": "paper"}, "stage1": {"iterations": 30000, "lr": 0.5},
                          "profiles": {"paper": {"stage1": {}}, "small": {"stage1": {"iterations": 100}}}})
    pf = ParamsFile.load(p)
    assert pf.get("stage1", pf.profile_of("demo"), Cfg).iterations == 100
    assert pf.get("stage1", pf.profile_of("demo"), Cfg).lr == 0.5
    assert pf.get("stage1", pf.profile_of("big"), Cfg).iterations == 30000
    with pytest.raises(ParamError, match=r"scenes\.nope: scene is not listed"):
        pf.profile_of("nope")
    with pytest.raises(ParamError, match=r"profiles\.paper\.stage2: missing"):
        pf.section("stage2", "paper")


def test_check_gives_a_config_built_in_python_the_loaders_errors():
    assert check(Cfg(iterations=3, lr=1, levels=["m"]), "stage1") == Cfg(3, 1.0, ("m",))  # converted as from YAML
    with pytest.raises(ParamError, match=r"^stage1\.inner\.k: expected an integer, got '3'"):
        check(Cfg(inner=Inner(k="3")), "stage1")
    with pytest.raises(ParamError, match=r"^stage1\.iterations: must be >= 1"):
        check(Cfg(iterations=0), "stage1")
    with pytest.raises(TypeError):
        check(Cfg, "stage1")


def test_profile_overrides_nested_groups_key_by_key(tmp_path):
    p = _write(tmp_path, {"scenes": {"demo": "small"}, "stage1": {"iterations": 30, "inner": {"k": 2}},
                          "profiles": {"small": {"stage1": {"inner": {"k": 5}}}}})
    pf = ParamsFile.load(p)
    assert pf.get("stage1", "small", Cfg) == Cfg(iterations=30, inner=Inner(5))


@pytest.mark.parametrize("namespace, data, msg", [
    ("stage1", {"seed": 1}, r"stage1\.seed: unknown parameter"),  # the seed is base.seed
    ("stage2", {"seed": 1}, r"stage2\.seed: unknown parameter"),
    ("segment", {"sam": {"levels": ["s"]}}, r"segment\.sam\.levels: unknown parameter"),  # segment.levels decides
])
def test_keys_that_would_do_nothing_are_refused(namespace, data, msg):
    """A key a stage accepted and then overrode (seed by base.seed, sam.levels by segment.levels) is an error."""
    from pipeline.preprocess.segmentation import SegmentConfig
    from pipeline.train.stage1_config import Stage1Config
    from pipeline.train.stage2 import Stage2Config

    cls = {"stage1": Stage1Config, "stage2": Stage2Config, "segment": SegmentConfig}[namespace]
    with pytest.raises(ParamError, match=msg):
        from_dict(cls, data, namespace)


def test_repo_params_yaml_is_valid():
    """Every stage namespace of the real params.yaml validates for every scene's profile."""
    import importlib

    from pipeline.cli import STAGE_MODULES
    from pipeline.core.context import make_context

    root = Path(__file__).resolve().parents[1]
    pf = ParamsFile.load(root / "params.yaml")
    for scene in pf.scenes():
        for m in STAGE_MODULES:
            try:
                mod = importlib.import_module(f"stages.{m}")
            except ModuleNotFoundError:
                continue
            if m == "synth":
                continue
            make_context(mod.NAME, tuple(mod.NAMESPACES), scene, None, root / "params.yaml", root)


def test_non_finite_floats_are_refused():
    import dataclasses as dc

    @dc.dataclass(frozen=True)
    class C:
        x: float = 1.0

    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ParamError, match="ns.x: expected a finite number"):
            from_dict(C, {"x": bad}, "ns")


@pytest.mark.parametrize("name", ["../../escape", "a/b", ".hidden", "", "..", "sc\udcffene", "a\\b"])
def test_scene_names_must_be_identifiers(name):
    from pipeline.core.params import check_scene_name

    with pytest.raises(ParamError, match="not an identifier"):
        check_scene_name(name, "scenes")


def test_yaml_error_names_the_line(tmp_path):
    p = tmp_path / "params.yaml"
    p.write_text("base:\n  seed: 0\nstage1:\n  iterations: [1, 2\n")
    with pytest.raises(ParamError, match=r"params.yaml: line \d+, column \d+: not valid YAML"):
        ParamsFile.load(p)


_KIND = choices({"a": 1, "b": 2})


@dataclass(frozen=True)
class _Chosen:
    kind: _KIND = "a"  # type: ignore[valid-type]


def test_choices_are_a_registrys_names_and_stay_strict():
    assert from_dict(_Chosen, {"kind": "b"}, "p: ns").kind == "b"
    with pytest.raises(ParamError) as e:
        from_dict(_Chosen, {"kind": "c"}, "p: ns")
    assert str(e.value) == "p: ns.kind: expected one of 'a', 'b', got 'c'"
    reg = {"x": None}
    tp = choices(reg)
    assert choice_names(tp) == ("x",)
    reg["y"] = None  # an entry added later is accepted: the names are read at each check
    assert choice_names(tp) == ("x", "y")
    with pytest.raises(TypeError):
        choices({})


@pytest.mark.parametrize("cls, key, registry", [
    ("pipeline.metrics.report.MetricsConfig", "protocol", "pipeline.metrics.lerf2d.PROTOCOLS"),
    ("pipeline.preprocess.segmentation.SegmentConfig", "backend", "pipeline.preprocess.segmentation.SEGMENT_BACKENDS"),
    ("pipeline.preprocess.embedding.EmbedConfig", "backend", "pipeline.preprocess.embedding.EMBED_BACKENDS"),
    ("pipeline.train.stage2.Stage2Config", "decoder", "pipeline.models.attention.DECODERS"),
])
def test_registry_choices_are_the_registry_keys(cls, key, registry):
    """A setting that names a registry entry accepts exactly the registry's names (no Literal copied elsewhere),
    and an unknown one is a one-line ParamError naming the key and the choices."""
    import importlib
    import typing

    def get(path):
        mod, name = path.rsplit(".", 1)
        return getattr(importlib.import_module(mod), name)

    c, reg = get(cls), get(registry)
    assert choice_names(typing.get_type_hints(c, include_extras=True)[key]) == tuple(reg)
    with pytest.raises(ParamError) as e:
        from_dict(c, {key: "nope"}, f"params.yaml: {key}space")
    want = ", ".join(map(repr, reg))
    assert str(e.value) == f"params.yaml: {key}space.{key}: expected one of {want}, got 'nope'"
