"""`facefit make-db --out DB --n N`: simulate a database of scans with ground truth (synth/make_db.py)."""
from __future__ import annotations

import argparse
import sys
import time

RESOLUTIONS = ("full", "low")  # synth.make_db.RESOLUTIONS (not imported here: it loads numpy)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="database folder (created; an existing one is completed)")
    parser.add_argument("--n", type=int, default=186, help="number of subjects (default 186, as the USF database)")
    parser.add_argument("--seed", type=int, default=0, help="population seed (default 0)")
    parser.add_argument("--workers", type=int, default=None, help="processes (default: [pipeline] workers, 0 there: all CPUs)")
    parser.add_argument("--dask-scheduler", default=None, metavar="ADDRESS",
                        help="run on a dask.distributed cluster at ADDRESS instead")
    parser.add_argument("--resolution", choices=RESOLUTIONS, default="full",
                        help="full: 360 x 524 grid and 1024 albedo; low: a small grid for fast fixtures")
    parser.add_argument("--first", type=int, default=0, help="index of the first subject (default 0)")
    parser.add_argument("--scanner", choices=["cylindrical", "structured-light"], default=None,
                        help="cylindrical (Cyberware-like, 360 degrees) or structured-light (frontal camera and "
                             "projector); default [scanner] kind")
    parser.add_argument("--force", action="store_true", help="simulate again scans that are complete")


def run(args: argparse.Namespace) -> int:
    from ..errors import check
    from ..pipeline.executors import default_workers
    from .make_db import make_db

    check(args.workers is None or args.workers >= 1, f"--workers {args.workers}: give 1 or more worker processes")
    t = time.perf_counter()
    report = make_db(args.out, args.n, args.seed, default_workers(args.workers), args.resolution,
                     args.dask_scheduler, args.first, args.scanner, force=args.force)
    failed = [r for r in report if "error" in r]
    made = sum(1 for r in report if not r.get("skipped") and "error" not in r)
    skipped = sum(1 for r in report if r.get("skipped"))
    print(f"make-db: {made} scans made, {skipped} already complete, {len(failed)} failed, "
          f"{time.perf_counter() - t:.1f} s -> {args.out}")
    for r in failed:
        print(f"  {r['id']}: {r['error']}", file=sys.stderr)
    return 1 if failed else 0
