"""Robustness to range noise: automatic fits of make-db scans with extra noise along the normals.

    python tools/bench_noise.py --db DB [--sigmas 0,0.3,0.5,1.0] [--limit 40] [--workers 2]

Each scan vertex moves along its normal by Gaussian noise of each --sigmas value (mm; seeded per
scan), on top of the scanner simulation's own 0.1-0.4 mm: a coarser sensor (a consumer depth camera,
photogrammetry). The fits are automatic (no landmarks) through `fit_scan`, as `facefit fit` runs
them; the table gives the landmark error against the truth, the fold-overs and the failures (an
error, or a mean landmark error over --fail-mm), and how often the pose search fell back to averaged
normals (`report.json: rigid.normals`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(REPO))


def noisy_vertices(vertices: np.ndarray, faces: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) vertices moved along their normals by N(0, sigma) mm each."""
    from facefit.mesh import vertex_normals

    return vertices + vertex_normals(vertices, faces) * rng.normal(0.0, sigma, (len(vertices), 1))


def fit_one(task: dict) -> dict:
    from bench_register import landmark_errors
    from facefit.io import read_scan
    from facefit.mesh import Mesh
    from facefit.register.fit import fit_scan

    db, sid, sigma = Path(task["db"]), task["scan"], task["sigma"]
    scan, _ = read_scan(db / "scans" / sid / "scan.obj", units="mm")
    truth = json.loads((db / "truth" / sid / "landmarks.json").read_text())["landmarks"]
    if sigma > 0:
        rng = np.random.default_rng([task["seed"], int(sid.lstrip("s") or 0)])
        scan = Mesh(noisy_vertices(scan.vertices, scan.faces, sigma, rng), scan.faces, uv=scan.uv, texture=scan.texture)
    r = fit_scan(scan, None)
    err = list(landmark_errors(r.landmarks, truth, list(r.landmarks)).values())
    return {"scan": sid, "sigma": sigma, "landmarks_mm": float(np.mean(err)), "foldovers": r.report["foldovers"],
            "averaged_normals": "normals" in r.report["rigid"], "confidence": r.report["confidence"]["value"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--db", required=True, help="a make-db database")
    ap.add_argument("--sigmas", default="0,0.3,0.5,1.0", help="comma list of noise levels (mm)")
    ap.add_argument("--limit", type=int, default=40, help="the first K scans (0: all)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=7, help="seed of the noise")
    ap.add_argument("--fail-mm", type=float, default=10.0, help="a mean landmark error over this is a failure")
    args = ap.parse_args(argv)
    from bench_junk import fit_summary
    from facefit.pipeline.executors import run_batch

    ids = sorted(p.name for p in (Path(args.db) / "scans").iterdir())
    ids = ids[: args.limit] if args.limit else ids
    print(f"{len(ids)} scans of {args.db}, automatic fits")
    print("| noise sigma mm | landmarks mean mm | worst scan mm | fold-overs | averaged normals | failed |")
    print("|---|---|---|---|---|---|")
    for sigma in (float(s) for s in args.sigmas.split(",") if s.strip()):
        tasks = [{"db": args.db, "scan": s, "sigma": sigma, "seed": args.seed} for s in ids]
        res = [(t["scan"], r, e) for t, r, e in run_batch(fit_one, tasks, workers=args.workers, desc=f"noise {sigma}")]
        done = [r for _, r, _ in res if r is not None]
        mean, worst, failed, errors = fit_summary(res, args.fail_mm)
        print(f"| {sigma:g} | {mean} | {worst} | {sum(r['foldovers'] for r in done)} | "
              f"{sum(r['averaged_normals'] for r in done)} | {failed} |", flush=True)
        print(errors, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
