"""`facefit status DB`: what is in a database and what each stage did (from its catalog)."""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import check


def add_arguments(p) -> None:
    p.add_argument("db", help="database folder (with catalog.sqlite)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--failed", metavar="STAGE", help="list the scans whose latest STAGE attempt failed, with errors")


def run(args) -> int:
    from .catalog import CATALOG_FILE, Catalog
    from .demo import stage_summary

    db = Path(args.db)
    check((db / CATALOG_FILE).is_file(), f"{db} has no {CATALOG_FILE}: give a database folder made by `facefit make-db`")
    if args.failed:
        for r in Catalog(db).results(args.failed, "failed", latest_only=True):
            print(f"{r['scan_id']}\t{r['error']}")
        return 0
    summary = stage_summary(db)
    if args.json:
        print(json.dumps(summary, indent=1, sort_keys=True))
        return 0
    print(f"{db}: {summary['scans']} scans")
    for stage, st in summary["stages"].items():
        counts = ", ".join(f"{k} {v}" for k, v in sorted(st["counts"].items()))
        secs = st.get("seconds")
        timing = f"; {secs['mean']:.2f} s mean, {secs['max']:.2f} s max per item" if secs else ""
        print(f"  {stage}: {counts}{timing}")
    return 0
