"""`facefit register DB`: fit the generic head to every scan of a database (register/batch.py)."""
from __future__ import annotations

import argparse
import sys

from .batch_config import METHODS, UNITS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("db", help="database folder (with catalog.sqlite and scans/)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes (default: [register_batch] workers in the config)")
    parser.add_argument("--dask-scheduler", metavar="ADDRESS", default=None,
                        help="run on a dask.distributed cluster at ADDRESS (e.g. tcp://host:8786) instead")
    parser.add_argument("--force", action="store_true", help="refit scans whose fit is already complete")
    parser.add_argument("--method", choices=METHODS, default="facefit",
                        help="facefit (default) or the paper's RBF + closest point")
    parser.add_argument("--units", choices=UNITS, default="auto", help="scan file units")
    parser.add_argument("--scan", dest="scan_ids", action="append", metavar="ID",
                        help="fit only this scan id (repeatable)")


def run(args: argparse.Namespace) -> int:
    from ..errors import check
    from .batch import register_database, summary_text

    check(args.workers is None or args.workers >= 1, f"--workers {args.workers}: give 1 or more worker processes")
    summary = register_database(args.db, workers=args.workers, dask_scheduler=args.dask_scheduler, force=args.force,
                                method=args.method, scan_ids=args.scan_ids, units=args.units)
    print(summary_text(summary))
    if not summary.records:
        print("register: the catalog has no scans: add scans with `facefit make-db`", file=sys.stderr)
    # a failed scan is recorded, not fatal: exit 1 so scripts notice, 0 when all fitted
    return 1 if summary.failed else 0
