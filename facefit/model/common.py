"""Small helpers the model commands share."""
from __future__ import annotations

import os
from pathlib import Path

from ..errors import FacefitError


def model_config():
    """The [model] section as a ModelConfig."""
    from ..config import load_config, section
    from .config import ModelConfig

    return section(load_config(), "model", ModelConfig)


def check_output_folder(path: str | os.PathLike, what: str, marker: str | None = None) -> Path:
    """An output folder that may be (re)written: not a file; if it exists and is not empty, it must hold
    `marker` (a file our own command writes), so a user's other folder is never replaced."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise FacefitError(f"{what} {path} is a file: give a folder path")
    if path.is_dir() and any(path.iterdir()) and marker and not (path / marker).exists():
        raise FacefitError(f"{what} {path} exists and is not one this command wrote (no {marker}): give a new or empty folder")
    parent = path.resolve().parent
    if not parent.exists():
        raise FacefitError(f"{what}: the folder {parent} does not exist: create it first")
    if not os.access(parent, os.W_OK):
        raise FacefitError(f"{what}: cannot write into {parent}: choose a writable location")
    return path


def print_result(text: str) -> None:
    """Print a command's result on stdout, flushed (a reader that stops early is handled by facefit.cli)."""
    import sys

    sys.stdout.write(text + "\n")
    sys.stdout.flush()
