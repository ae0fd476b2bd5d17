"""Configuration: configs/default.toml, optionally overlaid by a user TOML file.

Every constant of the paper is named once in configs/default.toml; code reads it through `load_config`.
"""
from __future__ import annotations

import copy
import hashlib
import json
import os
import tomllib
from functools import lru_cache
from pathlib import Path

from .errors import FacefitError

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "default.toml"


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


@lru_cache(maxsize=8)
def _read_toml(path: str) -> dict:
    p = Path(path)
    if not p.is_file():
        raise FacefitError(f"config file {p} not found: give an existing TOML file")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise FacefitError(f"config file {p} is not valid TOML ({exc}): fix the file") from exc


def load_config(user_path: str | os.PathLike | None = None) -> dict:
    """The default configuration, with `user_path` (or $FACEFIT_CONFIG) merged over it."""
    cfg = _read_toml(str(os.environ.get("FACEFIT_DEFAULT_CONFIG", DEFAULT_CONFIG)))
    user_path = user_path or os.environ.get("FACEFIT_CONFIG")
    if user_path:
        cfg = _merge(cfg, _read_toml(str(user_path)))
    return copy.deepcopy(cfg)


def config_hash(section: dict) -> str:
    """A stable hash of a configuration section, for cache keys."""
    return hashlib.sha256(json.dumps(section, sort_keys=True).encode()).hexdigest()[:16]
