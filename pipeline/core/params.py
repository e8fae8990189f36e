"""Typed, validated parameters.

`params.yaml` holds one namespace per stage (the paper's settings) plus `base` (seed, device), a `scenes:` map
from scene name to a settings *profile*, and `profiles:` whose entries override stage namespaces per profile,
mapping by mapping (`profiles.demo.stage1.schedule.iterations: 600`). DVC cannot merge dictionaries, so a stage
reads exactly three keys: `base`, `<namespace>` and `profiles.<profile>.<namespace>`; dvc.yaml declares those same
three keys for it, and a test checks that the two agree.

Every namespace is a frozen dataclass owned by the library code that uses it. `from_dict` turns YAML into that
dataclass and rejects unknown keys and wrong types *before any work starts*, naming the key.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

import yaml

from pipeline.core.errors import ParamError

T = TypeVar("T")


SCENE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")  # an identifier: never a path (no '/', no leading '.')


def check_scene_name(name: Any, where: str) -> str:
    """A scene name is a folder name under data/scenes and data/artifacts: refuse anything that could escape them
    ('../x', 'a/b', '.hidden', '') before any path is built from it."""
    if not isinstance(name, str) or SCENE_NAME.fullmatch(name) is None or len(name) > 128:
        shown = name.encode("utf-8", "backslashreplace").decode() if isinstance(name, str) else name
        raise ParamError(f"{where}: scene name {shown!r} is not an identifier (letters, digits, '_', '-', '.'; "
                         "not starting with '.')")
    return name


@dataclass(frozen=True)
class BaseParams:
    """Settings every stage shares."""

    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N

    def validate(self) -> None:
        if not (self.device in ("auto", "cpu", "cuda") or self.device.startswith("cuda:")):
            raise ParamError(f"base.device: expected auto, cpu, cuda or cuda:N, got {self.device!r}")


@dataclass(frozen=True)
class _Registry:
    """The annotation mark of a setting that names a registry entry: checked against the registry as it is now."""

    entries: Mapping[str, Any]


def choices(registry: Mapping[str, Any]) -> Any:
    """The annotation of a config field that picks a registry entry: a string that must be one of its names.

    Why: the names live in one place (the registry), so a new entry is a valid setting without editing a Literal
    elsewhere (also one added at run time, e.g. by a test), and `from_dict` still refuses any other name in one
    line naming the key and the choices."""
    names = tuple(registry)
    if not names or not all(isinstance(n, str) for n in names):
        raise TypeError(f"a registry needs string names, got {names!r}")  # a bug in a registry
    return typing.Annotated[str, _Registry(registry)]


def choice_names(tp: Any) -> tuple[str, ...]:
    """The names a `choices(...)` annotation accepts now."""
    return tuple(next(m.entries for m in get_args(tp)[1:] if isinstance(m, _Registry)))


def study(*variants: tuple[str, str, Any]) -> dict:
    """`dataclasses.field(metadata=...)` for a setting the paper ablates: one (DVC experiment name, label, value)
    per variant. `opengaff study` queues an experiment per variant it finds on the configs (the field's default is
    the full method), so a new ablation switch is its field and the code it switches, nothing else."""
    return {"study": tuple(variants)}


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(tp: Any, value: Any, where: str) -> Any:
    """Check `value` against the annotation `tp`; return it converted (lists -> tuples, dicts -> dataclasses)."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, where)
            except ParamError as e:
                errors.append(str(e))
        raise ParamError(errors[0] if len(errors) == 1 else f"{where}: {value!r} matches none of "
                         f"{', '.join(_type_name(a) for a in args)}")
    if origin is typing.Annotated and any(isinstance(m, _Registry) for m in get_args(tp)[1:]):
        tp = Literal[choice_names(tp)]  # the registry's names as they are at this call
        origin = Literal
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices or isinstance(value, bool) != any(isinstance(c, bool) for c in choices):
            raise ParamError(f"{where}: expected one of {', '.join(map(repr, choices))}, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ParamError(f"{where}: expected a list, got {value!r} ({type(value).__name__})")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ParamError(f"{where}: expected a list of {len(args)} items, got {len(value)}")
            return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        item = args[0] if args else Any
        return tuple(_convert(item, v, f"{where}[{i}]") for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, dict):
            raise ParamError(f"{where}: expected a mapping, got {value!r}")
        kt, vt = get_args(tp) or (Any, Any)
        return {_convert(kt, k, f"{where}"): _convert(vt, v, f"{where}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ParamError(f"{where}: expected true/false, got {value!r} ({type(value).__name__})")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamError(f"{where}: expected an integer, got {value!r} ({type(value).__name__})")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            hint = " (YAML reads 1e-3 as text: write 1.0e-3)" if isinstance(value, str) else ""
            raise ParamError(f"{where}: expected a number, got {value!r} ({type(value).__name__}){hint}")
        if not math.isfinite(float(value)):  # YAML's .nan / .inf: never a meaningful setting
            raise ParamError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ParamError(f"{where}: expected text, got {value!r} ({type(value).__name__})")
        return value
    raise TypeError(f"unsupported parameter annotation {tp!r} at {where}")  # a bug in a config class


def from_dict(cls: type[T], data: Any, where: str) -> T:
    """Build the frozen dataclass `cls` from a YAML mapping, rejecting unknown keys and wrong types."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ParamError(f"{where}: expected a mapping of settings, got {data!r}")
    hints = typing.get_type_hints(cls, include_extras=True)
    known = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(map(str, data)) - set(known))
    if unknown:
        raise ParamError(f"{where}.{unknown[0]}: unknown parameter (known: {', '.join(sorted(known))})")
    kwargs = {k: _convert(hints[k], v, f"{where}.{k}") for k, v in data.items()}
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ParamError as e:
            msg = str(e)
            ns = where.rsplit(": ", 1)[-1]
            if msg.startswith(ns + "."):  # the config already named its namespace
                msg = msg[len(ns) + 1:]
            raise ParamError(msg if msg.startswith(where) else f"{where}.{msg}") from None
    return obj


def check(obj: T, where: str) -> T:
    """A config built in Python (tests, benchmarks) through `from_dict`: the same type errors and validate() rules
    as from params.yaml, named from `where`; returns the loader's copy (lists as tuples, ints as floats where a
    float is declared)."""
    if not dataclasses.is_dataclass(obj) or isinstance(obj, type):
        raise TypeError(f"check expects a config dataclass instance, got {obj!r}")
    return from_dict(type(obj), to_dict(obj), where)


def to_dict(obj: Any) -> Any:
    """Plain JSON-able form of a config (recorded in every store's attributes)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): to_dict(v) for k, v in obj.items()}
    return obj


def deep_merge(base: dict, over: dict) -> dict:
    """`over` on top of `base`, mapping by mapping (how a profile overrides a namespace)."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


@dataclass(frozen=True)
class ParamsFile:
    """A parsed params.yaml: the three keys a stage may read, per scene."""

    path: Path
    doc: dict

    @classmethod
    def load(cls, path: Path) -> "ParamsFile":
        path = Path(path)
        if not path.is_file():
            raise ParamError(f"{path}: parameters file not found")
        try:
            doc = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
            at = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
            what = getattr(e, "problem", None) or str(e).splitlines()[0]
            raise ParamError(f"{path}: {at}not valid YAML ({what})") from None
        except (OSError, UnicodeDecodeError) as e:
            raise ParamError(f"{path}: unreadable parameters file ({type(e).__name__}: {e})") from None
        if not isinstance(doc, dict):
            raise ParamError(f"{path}: expected a mapping of namespaces at the top level")
        return cls(path, doc)

    def scenes(self) -> dict[str, str]:
        scenes = self.doc.get("scenes")
        if not isinstance(scenes, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                                   for k, v in scenes.items()):
            raise ParamError(f"{self.path}: scenes: expected a mapping scene name -> profile name")
        for name in scenes:
            check_scene_name(name, f"{self.path}: scenes")
        return scenes

    def profile_of(self, scene: str) -> str:
        check_scene_name(scene, "scene argument")
        scenes = self.scenes()
        if scene not in scenes:
            raise ParamError(f"{self.path}: scenes.{scene}: scene is not listed (listed: {', '.join(scenes)})")
        return scenes[scene]

    def section(self, namespace: str, profile: str) -> dict:
        """`<namespace>` merged with `profiles.<profile>.<namespace>` (the only keys a stage reads)."""
        base = self.doc.get(namespace, {})
        if base is None:
            base = {}
        if not isinstance(base, dict):
            raise ParamError(f"{self.path}: {namespace}: expected a mapping of settings")
        profiles = self.doc.get("profiles")
        if not isinstance(profiles, dict) or profile not in profiles:
            raise ParamError(f"{self.path}: profiles.{profile}: profile is not defined")
        prof = profiles[profile] or {}
        if not isinstance(prof, dict) or namespace not in prof:
            raise ParamError(f"{self.path}: profiles.{profile}.{namespace}: missing (DVC tracks this key for "
                             f"every stage; write `{namespace}: {{}}` for no overrides)")
        over = prof[namespace] or {}
        if not isinstance(over, dict):
            raise ParamError(f"{self.path}: profiles.{profile}.{namespace}: expected a mapping of settings")
        return deep_merge(base, over)

    def get(self, namespace: str, profile: str, cls: type[T]) -> T:
        return from_dict(cls, self.section(namespace, profile), f"{self.path.name}: {namespace}")

    def scene_entry(self, namespace: str, scene: str, cls: type[T]) -> T:
        """`<namespace>.<scene>` (per-scene settings such as the synthetic generator's)."""
        check_scene_name(scene, "scene argument")
        ns = self.doc.get(namespace)
        if not isinstance(ns, dict) or scene not in ns:
            raise ParamError(f"{self.path}: {namespace}.{scene}: missing (scenes {namespace} can make: "
                             f"{', '.join(ns) if isinstance(ns, dict) else 'none'})")
        return from_dict(cls, ns[scene], f"{self.path.name}: {namespace}.{scene}")

    def base(self, profile: str) -> BaseParams:
        return self.get("base", profile, BaseParams)


def resolve_device(device: str) -> "Any":
    """`auto` picks CUDA when present; an explicit cuda on a machine without one is a clear error."""
    import torch

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ParamError(f"base.device: {device!r} requested but no CUDA device is available (use auto or cpu)")
    return torch.device(device)
