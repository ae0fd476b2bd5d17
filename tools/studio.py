#!/usr/bin/env python3
"""`facefit studio` as a script: python tools/studio.py ARGS is facefit studio ARGS."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from facefit.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["studio", *sys.argv[1:]]))
