"""Configuration: the defaults shipped in the package (facefit/data/default.toml, also seen as
configs/default.toml), optionally overlaid by a user TOML file, validated when it is read.

Two layers of checking:
- every user file is checked against the defaults when it is read (`load_config`): an unknown section
  or key is refused with the closest valid name, and a value of the wrong type (a string where the
  default is a number, ...) is refused, before any work starts;
- a stage reads its section as a frozen dataclass (`section(cfg, "model", ModelConfig)`), whose
  fields carry ranges and choices (`spec(range=(0, 1))`, `spec(choices=(...))`). The classes are
  listed in SECTION_CLASSES (light modules, no numpy) so that `load_config` checks their ranges too.

Defaults live only in the TOML file: a section class declares types and bounds, never values.
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import hashlib
import importlib
import json
import os
import tomllib
import types
import typing
from functools import lru_cache
from pathlib import Path
from typing import Any, TypeVar

from .errors import FacefitError

DEFAULT_CONFIG = Path(__file__).resolve().parent / "data" / "default.toml"

# dotted section path -> "module:Class" of its frozen dataclass (modules import nothing heavy);
# load_config builds each one, so a bad value is refused when the file is read
SECTION_CLASSES: dict[str, str] = {
    "assets": "facefit.head_config:AssetsConfig",
    "generic": "facefit.head_config:GenericConfig",
    "annotation": "facefit.head_config:AnnotationConfig",
    "io": "facefit.io.config:IoConfig",
    "register_batch": "facefit.register.batch_config:RegisterBatchConfig",
    "scan_resolution": "facefit.register.decimate_config:ScanResolutionConfig",
    "bench_register": "facefit.register.batch_config:BenchRegisterConfig",
    "synth": "facefit.synth.config:SynthConfig",
    "synth.slider_sd": "facefit.synth.config:SliderSdConfig",
    "scanner": "facefit.synth.config:ScannerConfig",
    "scanner.structured_light": "facefit.synth.config:StructuredLightConfig",
    "pipeline": "facefit.pipeline.config:PipelineConfig",
    "demo": "facefit.pipeline.config:DemoConfig",
    "register": "facefit.register.config:RegisterConfig",
    "register.surface": "facefit.register.config:SurfaceConfig",
    "register.rigid": "facefit.register.config:RigidConfig",
    "register.prior": "facefit.register.config:PriorConfig",
    "register.profile": "facefit.register.config:ProfileConfig",
    "register.features": "facefit.register.config:FeaturesConfig",
    "register.nonrigid": "facefit.register.config:NonrigidConfig",
    "register.warp": "facefit.register.config:WarpConfig",
    "register.local": "facefit.register.config:LocalConfig",
    "register.unfold": "facefit.register.config:UnfoldConfig",
    "register.quality": "facefit.register.config:QualityConfig",
    "register.evidence": "facefit.register.config:EvidenceConfig",
    "register.hair": "facefit.register.hair_config:HairConfig",
    "register.noise": "facefit.register.hair_config:NoiseConfig",
    "register.shape_evidence": "facefit.register.config:ShapeEvidenceConfig",
    "cleanup": "facefit.register.config:CleanupConfig",
    "rbf": "facefit.register.config:RBFConfig",
    "model": "facefit.model.config:ModelConfig",
    "texture": "facefit.texture.config:TextureConfig",
    "texture.ears": "facefit.texture.ears_config:EarConfig",
    "morph": "facefit.texture.ears_config:MorphConfig",
    "studio": "facefit.studio.config:StudioConfig",
    "view": "facefit.studio.config:ViewConfig",
}

# "module:NAME" of dicts {old dotted key: its new dotted key}: a user file with a key that moved is told
# where it is now
MOVED_KEY_TABLES: tuple[str, ...] = ("facefit.register.config:MOVED_KEYS",)

T = TypeVar("T", bound="Section")


def spec(*, range: tuple[float | None, float | None] | None = None, choices: tuple | None = None,  # noqa: A002
         doc: str = "") -> Any:
    """A section field with no default (the value comes from the TOML) and optional bounds:
    range=(lo, hi) inclusive, either end None for open; choices: the allowed values."""
    return dataclasses.field(metadata={"range": range, "choices": choices, "doc": doc})


@dataclasses.dataclass(frozen=True)
class Section:
    """Base of the typed, frozen configuration sections. Subclasses are frozen dataclasses whose
    fields are declared with `spec()`; `from_dict` checks names, types, ranges and choices."""

    @classmethod
    def from_dict(cls: type[T], values: dict, where: str) -> T:
        hints = typing.get_type_hints(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        for key in values:
            if key not in names:
                raise FacefitError(f"unknown key {where}.{key}{_did_you_mean(key, names)}")
        missing = [n for n in names if n not in values]
        if missing:
            raise FacefitError(f"section [{where}] lacks {', '.join(missing)}: add them (see the default configuration)")
        out = {}
        for f in dataclasses.fields(cls):
            out[f.name] = _check_value(values[f.name], hints[f.name], f"{where}.{f.name}", f.metadata)
        return cls(**out)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _did_you_mean(key: str, names) -> str:
    close = difflib.get_close_matches(key, list(names), n=1, cutoff=0.6)
    return f": did you mean {close[0]}?" if close else f" (valid: {', '.join(sorted(names))})"


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _check_value(value, tp, where: str, meta) -> Any:
    """value checked against the annotation tp (bool, int, float, str, list[X], tuple[X, ...],
    X | None) and the field's range / choices; ints are accepted for floats. Returns the value
    (lists become tuples, so sections stay hashable and frozen)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        errors = []
        for a in inner:
            try:
                return _check_value(value, a, where, meta)
            except FacefitError as exc:
                errors.append(str(exc))
        raise FacefitError(errors[0])
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise FacefitError(f"{where} must be a list, got {value!r}: fix the configuration")
        args = [a for a in typing.get_args(tp) if a is not Ellipsis] or [Any]
        return tuple(_check_value(v, args[0], f"{where}[{i}]", meta) for i, v in enumerate(value))
    if tp is Any:
        return value
    if tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, tp)
    if not ok:
        raise FacefitError(f"{where} must be {_type_name(tp)}, got {value!r}: fix the configuration")
    rng, choices = (meta or {}).get("range"), (meta or {}).get("choices")
    if rng is not None and isinstance(value, (int, float)):
        lo, hi = rng
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            bounds = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
            raise FacefitError(f"{where} = {value!r} is outside {bounds}: fix the configuration")
    if choices is not None and value not in choices:
        raise FacefitError(f"{where} = {value!r} is not one of {', '.join(map(str, choices))}: fix the configuration")
    return value


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _same_kind(default, value) -> bool:
    """Whether a user value may replace a default: same JSON kind (ints count as floats)."""
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(default, bool) and isinstance(value, bool)
    if isinstance(default, (int, float)):
        return isinstance(value, (int, float))
    if isinstance(default, list):
        return isinstance(value, list)
    return isinstance(value, type(default))


def check_overlay(defaults: dict, over: dict, where: str = "") -> None:
    """Refuse a user configuration key that the defaults do not have (with the closest valid name)
    or whose value is not of the default's kind."""
    for key, value in over.items():
        path = f"{where}.{key}" if where else key
        if key not in defaults:
            kind = "section" if isinstance(value, dict) else "key"
            moved = _moved_keys().get(path)
            if moved is not None:
                section_name, name = moved.rsplit(".", 1)
                raise FacefitError(f"unknown {kind} {path}: it moved to [{section_name}] {name}")
            raise FacefitError(f"unknown {kind} {path}{_did_you_mean(key, defaults)}")
        d = defaults[key]
        if isinstance(d, dict):
            if not isinstance(value, dict):
                raise FacefitError(f"{path} is a section: write it as [{path}]")
            check_overlay(d, value, path)
        elif not _same_kind(d, value):
            raise FacefitError(f"{path} must be {type(d).__name__} like its default {d!r}, got {value!r}: "
                               "fix the configuration")


@lru_cache(maxsize=1)
def _moved_keys() -> dict[str, str]:
    out: dict[str, str] = {}
    for spec_ in MOVED_KEY_TABLES:
        module, name = spec_.split(":")
        out.update(getattr(importlib.import_module(module), name))
    return out


@lru_cache(maxsize=8)
def _read_toml(path: str) -> dict:
    p = Path(path)
    if not p.is_file():
        raise FacefitError(f"config file {p} not found: give an existing TOML file")
    try:
        return tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise FacefitError(f"config file {p} is not valid TOML ({exc}): fix the file") from exc


def _subsection(cfg: dict, path: str) -> dict:
    node = cfg
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            raise FacefitError(f"the configuration has no section [{path}]")
        node = node[part]
    return node


def _own_values(node: dict, path: str) -> dict:
    """A section's own keys: the sub-tables that are sections of their own are left out."""
    return {k: v for k, v in node.items() if not (isinstance(v, dict) and f"{path}.{k}" in SECTION_CLASSES)}


def _section_class(path: str) -> type[Section]:
    module, name = SECTION_CLASSES[path].split(":")
    return getattr(importlib.import_module(module), name)


def section(cfg: dict, path: str, cls: type[T] | None = None) -> T:
    """The section at dotted `path` of a configuration dict, as its frozen dataclass (cls, or the
    class SECTION_CLASSES names). Its own sub-sections are not part of it."""
    cls = cls or _section_class(path)
    return cls.from_dict(_own_values(_subsection(cfg, path), path), path)


def validate(cfg: dict) -> dict:
    """Build every section that has a class, so that a value out of range fails now, not after the work."""
    for path in SECTION_CLASSES:
        section(cfg, path)
    return cfg


def checked_stamp(*paths: str) -> Path | None:
    """The file whose presence records that the configuration made of these TOML files (in order) passed
    its checks with the present section classes: $FACEFIT_HOME/config-checked/<a hash of the files'
    bytes and of the size and time of every module that defines a section class or a moved-keys table>.
    Checking builds every section (importing ~15 modules: 40-50 ms of each command's start); a text
    checked once need not be checked again until it or the code changes. None: a file is missing."""
    from .home import facefit_home

    h = hashlib.sha256()
    try:
        for p in paths:
            data = Path(p).read_bytes()
            h.update(len(data).to_bytes(8, "little") + data)
        package = Path(__file__).resolve().parent
        modules = {spec_.split(":")[0] for spec_ in (*SECTION_CLASSES.values(), *MOVED_KEY_TABLES)} | {__name__}
        for module in sorted(modules):
            where = package.joinpath(*module.split(".")[1:])
            source = where.with_suffix(".py") if where.with_suffix(".py").is_file() else where / "__init__.py"
            st = source.stat()
            h.update(f"{module}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    except OSError:
        return None
    return facefit_home() / "config-checked" / h.hexdigest()


def _record_checked(stamp: Path | None) -> None:
    """Leave the stamp of a configuration that passed its checks (an unwritable cache: checked every time)."""
    if stamp is None:
        return
    try:
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.touch()
    except OSError:
        pass


@lru_cache(maxsize=8)
def _validated_once(default_path: str) -> None:
    stamp = checked_stamp(default_path)
    if stamp is not None and stamp.is_file():
        return
    try:
        validate(_read_toml(default_path))
    except FacefitError as exc:
        raise FacefitError(f"the default configuration {default_path} is invalid ({exc}): reinstall facefit") from None
    _record_checked(stamp)


def load_config(user_path: str | os.PathLike | None = None) -> dict:
    """The default configuration, with `user_path` (or $FACEFIT_CONFIG) merged over it, checked
    against the defaults (unknown keys, types) and every section class (ranges, choices)."""
    default_path = str(os.environ.get("FACEFIT_DEFAULT_CONFIG", DEFAULT_CONFIG))
    cfg = _read_toml(default_path)
    _validated_once(default_path)
    user_path = user_path or os.environ.get("FACEFIT_CONFIG")
    if user_path:
        try:
            mtime = os.stat(user_path).st_mtime_ns
        except OSError:
            mtime = None  # _read_toml says the file is missing
        cfg = _merged_checked(default_path, str(user_path), mtime)
    return copy.deepcopy(cfg)


@lru_cache(maxsize=8)
def _merged_checked(default_path: str, user_path: str, mtime_ns: int | None) -> dict:
    """The defaults with the user file merged over it, checked once per file path and mtime (the
    check costs ~5 ms, and load_config is called by every stage). Callers must copy the result."""
    cfg = _read_toml(default_path)
    over = _read_toml(user_path)
    stamp = checked_stamp(default_path, user_path)
    if stamp is not None and stamp.is_file():
        return _merge(cfg, over)
    try:
        check_overlay(cfg, over)
    except FacefitError as exc:
        raise FacefitError(f"{user_path}: {exc}") from None
    cfg = _merge(cfg, over)
    try:
        validate(cfg)
    except FacefitError as exc:
        raise FacefitError(f"{user_path}: {exc}") from None
    _record_checked(stamp)
    return cfg


def config_hash(section: dict) -> str:
    """A stable hash of a configuration section, for cache keys."""
    return hashlib.sha256(json.dumps(section, sort_keys=True, default=str).encode()).hexdigest()[:16]
