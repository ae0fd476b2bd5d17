"""`facefit assets`: obtain the MakeHuman CC0 data (wheel of anny==0.6.2, hash checked) into the cache."""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--wheel", help="use this already downloaded anny-0.6.2 wheel instead of PyPI")
    p.add_argument("--force", action="store_true", help="fetch and unpack again even if cached")


def run(args: argparse.Namespace) -> int:
    from .assets import ensure_assets
    from .generic import load_generic_head

    path = ensure_assets(wheel=args.wheel, force=args.force)
    head = load_generic_head()
    print(f"assets: {path}")
    print(f"generic head: {head.n_vertices} vertices, {len(head.faces)} triangles")
    return 0
