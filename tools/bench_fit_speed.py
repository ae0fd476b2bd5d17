#!/usr/bin/env python
"""Time `facefit fit` (fully automatic) on the scans of a simulated database, the way a user runs it.

    python tools/bench_fit_speed.py --db DB [--limit 6] [--repeat 1] [--out docs/fit_speed.md]

For each scan: the command's wall time (a fresh process: interpreter start and imports included),
the fit's own time from reading to writing (`report.json` seconds.command: the command times reading
and writing around fit_scan; the library imports, ~0.5 s of Open3D, are timed apart as `imports`),
each step, and the command's peak memory. Prints a table and writes it
as markdown. Run it on an otherwise idle machine: the figures are what it measures there.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
STEPS = ["imports", "read", "cleanup", "surface", "rigid", "shape_prior_load", "feature_points", "rbf_warp",
         "local_deformation", "write"]


def time_one(scan: Path, out: Path) -> dict:
    """Run `facefit fit scan --out out` in a fresh process; wall seconds, its peak RSS (MB), report."""
    t0 = time.perf_counter()
    # this checkout's facefit, not whichever one is installed
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    proc = subprocess.run([sys.executable, "-m", "facefit.cli", "fit", str(scan), "--out", str(out)],
                          capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"bench_fit_speed: facefit fit {scan} failed ({proc.returncode}): {proc.stderr.strip()}")
    report = json.loads((out / "report.json").read_text())
    return {"wall": wall, "peak_mb": float(report.get("peak_memory_mb", float("nan"))), "report": report}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--db", type=Path, required=True, help="a database made by `facefit make-db`")
    p.add_argument("--limit", type=int, default=6, help="scans to time (the first of the catalog order)")
    p.add_argument("--repeat", type=int, default=1, help="runs per scan (the fastest is kept)")
    p.add_argument("--out", type=Path, default=None, help="also write the table here (markdown)")
    args = p.parse_args(argv)

    scans = sorted((args.db / "scans").glob("*/scan.*"))
    scans = [s for s in scans if s.suffix in (".obj", ".ply", ".stl", ".off", ".glb")][: args.limit]
    if not scans:
        print(f"bench_fit_speed: no scans under {args.db / 'scans'}: make some with `facefit make-db`", file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for scan in scans:
            best = None
            for k in range(args.repeat):
                r = time_one(scan, Path(tmp) / f"{scan.parent.name}_{k}")
                best = r if best is None or r["wall"] < best["wall"] else best
            sec = best["report"]["seconds"]
            rows.append({"scan": scan.parent.name, "points": best["report"]["scan_vertices"], "wall": best["wall"],
                         "fit": sec.get("command", sec["total"]), "peak_mb": best["peak_mb"],
                         "steps": {k: sec.get(k, 0.0) for k in STEPS}})
            print(f"{scan.parent.name}: {best['report']['scan_vertices']} points, command {best['wall']:.2f} s, "
                  f"read..write {rows[-1]['fit']:.2f} s", flush=True)

    head = "| scan | points | command s | read..write s | " + " | ".join(STEPS) + " | peak MB |"
    lines = [f"Measured by `python tools/bench_fit_speed.py --db DB --limit {args.limit} --repeat {args.repeat}` "
             f"on {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average "
             f"{os.getloadavg()[0]:.1f} at the end.", "", head, "|" + "---|" * (5 + len(STEPS))]
    for r in rows:
        lines.append(f"| {r['scan']} | {r['points']} | {r['wall']:.2f} | {r['fit']:.2f} | "
                     + " | ".join(f"{r['steps'][k]:.2f}" for k in STEPS) + f" | {r['peak_mb']:.0f} |")
    med = {k: float(np.median([r["steps"][k] for r in rows])) for k in STEPS}
    lines.append(f"| **median** | {int(np.median([r['points'] for r in rows]))} | "
                 f"{np.median([r['wall'] for r in rows]):.2f} | {np.median([r['fit'] for r in rows]):.2f} | "
                 + " | ".join(f"{med[k]:.2f}" for k in STEPS) + f" | {np.median([r['peak_mb'] for r in rows]):.0f} |")
    table = "\n".join(lines)
    print(table)
    if args.out:
        args.out.write_text("# `facefit fit` speed\n\n" + table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
