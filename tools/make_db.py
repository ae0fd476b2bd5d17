#!/usr/bin/env python
"""Thin script: `python tools/make_db.py --n 186 --out DB` is `facefit make-db ...`."""
import sys

from facefit.cli import main

if __name__ == "__main__":
    sys.exit(main(["make-db", *sys.argv[1:]]))
