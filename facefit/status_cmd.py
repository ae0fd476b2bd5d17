"""`facefit status DB`: what is in a database and what each stage did (from its catalog)."""
from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("db", help="database folder (with catalog.sqlite)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--failed", metavar="STAGE", help="list the scans whose latest STAGE attempt failed, with errors")
    p.add_argument("--fits", action="store_true",
                   help="list every scan's latest fit: status, confidence (value and level), bound face share, reasons")


def fit_rows(catalog) -> list[dict]:
    """The latest `register` record of each scan with its confidence (from the fit's catalog metrics)."""
    rows = []
    for r in catalog.results("register", latest_only=True):
        m = r["metrics"] or {}
        rows.append({"scan_id": r["scan_id"], "status": r["status"], "confidence": m.get("confidence"),
                     "level": m.get("confidence_level"), "face_bound_fraction": m.get("face_bound_fraction"),
                     "reasons": m.get("confidence_reasons") or ([r["error"]] if r["error"] else [])})
    return rows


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
    if args.fits:
        rows = fit_rows(catalog)
        if args.json:
            print(json.dumps(rows, indent=1))
            return 0
        for f in rows:
            conf = "-" if f["confidence"] is None else f"{f['confidence']:.2f} {f['level']}"
            bound = "-" if f["face_bound_fraction"] is None else f"{100 * f['face_bound_fraction']:.0f}%"
            print(f"{f['scan_id']}\t{f['status']}\tconfidence {conf}\tface bound {bound}\t{'; '.join(f['reasons'])}")
        return 0
    summary = stage_summary(catalog)
    summary["claims"] = catalog.claims()
    levels: dict[str, int] = {}
    for f in fit_rows(catalog):
        if f["level"]:
            levels[f["level"]] = levels.get(f["level"], 0) + 1
    if levels:
        summary["fit_confidence_levels"] = levels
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
        if stage == "register" and levels:
            print("    fit confidence: " + ", ".join(f"{k} {levels[k]}" for k in ("high", "medium", "low") if k in levels)
                  + " (facefit status DB --fits lists each)")
    return 0
