"""Where facefit keeps what it makes once and reuses (a light module: the configuration's check uses it
before anything heavy is imported)."""
from __future__ import annotations

import os
from pathlib import Path


def facefit_home() -> Path:
    """$FACEFIT_HOME, default $XDG_CACHE_HOME/facefit (~/.cache/facefit)."""
    env = os.environ.get("FACEFIT_HOME")
    if env:
        return Path(env).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")).expanduser() / "facefit"
