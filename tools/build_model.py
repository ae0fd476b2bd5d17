#!/usr/bin/env python3
"""`facefit build-model` as a script: python tools/build_model.py ARGS is facefit build-model ARGS."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from facefit.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["build-model", *sys.argv[1:]]))
