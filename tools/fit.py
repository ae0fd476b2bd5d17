#!/usr/bin/env python3
"""`facefit fit` as a script: python tools/fit.py ARGS is facefit fit ARGS."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from facefit.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["fit", *sys.argv[1:]]))
