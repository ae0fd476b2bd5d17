"""Small helpers the model commands share."""
from __future__ import annotations


def model_config():
    """The [model] section as a ModelConfig."""
    from ..config import load_config, section
    from .config import ModelConfig

    return section(load_config(), "model", ModelConfig)


def print_result(text: str) -> None:
    """Print a command's result on stdout, flushed (a reader that stops early is handled by facefit.cli)."""
    import sys

    sys.stdout.write(text + "\n")
    sys.stdout.flush()
