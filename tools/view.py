#!/usr/bin/env python3
"""`facefit view` as a script: python tools/view.py ARGS is facefit view ARGS."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from facefit.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["view", *sys.argv[1:]]))
