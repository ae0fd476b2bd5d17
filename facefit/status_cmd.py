"""`facefit status DB`: what is in a database and what each stage did (from its catalog)."""
from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("db", help="database folder (with catalog.sqlite)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--failed", metavar="STAGE", help="list the scans whose latest STAGE attempt failed, with errors")


def run(args: argparse.Namespace) -> int:
    from .errors import check
    from .pipeline.catalog import Catalog, stage_summary
    from .pipeline.layout import DatabaseLayout

    layout = DatabaseLayout(args.db)
    check(layout.is_database(),
          f"{layout.root} has no {layout.catalog.name}: give a database folder made by `facefit make-db`")
    catalog = Catalog(layout.root)
    if args.failed:
        stages = catalog.stages()
        check(args.failed in stages, f"--failed {args.failed}: no stage of that name has run on {layout.root}; "
                                     f"give one of: {', '.join(stages) or '(none has run yet)'}")
        for r in catalog.results(args.failed, "failed", latest_only=True):
            print(f"{r['scan_id']}\t{r['error']}")
        return 0
    summary = stage_summary(catalog)
    summary["claims"] = catalog.claims()
    if args.json:
        print(json.dumps(summary, indent=1, sort_keys=True))
        return 0
    print(f"{layout.root}: {summary['scans']} scans")
    for stage, st in summary["stages"].items():
        counts = ", ".join(f"{k} {v}" for k, v in sorted(st["counts"].items()))
        secs = st.get("seconds")
        timing = f"; {secs['mean']:.2f} s mean, {secs['max']:.2f} s max per item" if secs else ""
        busy = sum(c["stage"] == stage for c in summary["claims"])
        print(f"  {stage}: {counts}{timing}" + (f"; {busy} being worked on now" if busy else ""))
    return 0
