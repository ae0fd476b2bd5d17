"""Robustness to junk: automatic fits of make-db scans with floating pieces added.

    python tools/bench_junk.py --db DB [--pieces 6] [--limit 40] [--workers 2] [--cloud]

Each scan gets `--pieces` noisy square patches (15-35 mm a side, 0.5 mm noise, random orientation and
winding) 0.6-1.0 scan extents from its centre, the stray bits a real scanner picks up (a hand, a
chair, a strand of hair). The fits are automatic (no landmarks) through `fit_scan`, as `facefit fit`
runs them; the table gives the landmark error against the truth with and without the junk, and the
failures (an error, or a mean landmark error over 10 mm). `--cloud` drops the triangles.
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


def junk_patches(scan_vertices: np.ndarray, pieces: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (k, 3), faces (t, 3)) of `pieces` noisy square patches around (n, 3) scan vertices;
    face indices start at 0."""
    centre = scan_vertices.mean(0)
    extent = float(np.ptp(scan_vertices, 0).max())
    k = 12
    i = np.arange(k * k).reshape(k, k)
    quads = np.stack([i[:-1, :-1], i[1:, :-1], i[1:, 1:], i[:-1, 1:]], -1).reshape(-1, 4)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    V, F = [], []
    for p in range(pieces):
        side = rng.uniform(15.0, 35.0)
        u, v = np.meshgrid(np.linspace(0.0, side, k), np.linspace(0.0, side, k))
        P = np.stack([u.ravel(), v.ravel(), rng.normal(0.0, 0.5, k * k)], 1)
        Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))  # any orientation, either winding
        d = rng.normal(size=3)
        V.append(P @ Q.T + centre + d / np.linalg.norm(d) * rng.uniform(0.6, 1.0) * extent)
        F.append(tris + p * k * k)
    return np.concatenate(V), np.concatenate(F)


def fit_one(task: dict) -> dict:
    from bench_register import landmark_errors
    from facefit.io import read_scan
    from facefit.mesh import Mesh
    from facefit.register.fit import fit_scan

    db, sid = Path(task["db"]), task["scan"]
    scan, _ = read_scan(db / "scans" / sid / "scan.obj", units="mm")
    truth = json.loads((db / "truth" / sid / "landmarks.json").read_text())["landmarks"]
    if task["pieces"]:
        JV, JF = junk_patches(scan.vertices, task["pieces"], np.random.default_rng([task["seed"], int(sid.lstrip("s") or 0)]))
        uv = None if scan.uv is None else np.vstack([scan.uv, np.zeros((len(JV), 2))])
        scan = Mesh(np.vstack([scan.vertices, JV]), np.vstack([scan.faces, JF + scan.n_vertices]), uv=uv)
    if task["cloud"]:
        scan = Mesh(scan.vertices, np.zeros((0, 3), np.int64))
    r = fit_scan(scan, None)
    err = list(landmark_errors(r.landmarks, truth, list(r.landmarks)).values())
    return {"scan": sid, "pieces": task["pieces"], "landmarks_mm": float(np.mean(err)),
            "confidence": r.report["confidence"]["value"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--db", required=True, help="a make-db database")
    ap.add_argument("--pieces", type=int, default=6, help="junk patches added to each scan")
    ap.add_argument("--limit", type=int, default=40, help="the first K scans (0: all)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=99, help="seed of the junk")
    ap.add_argument("--cloud", action="store_true", help="fit the scans as point clouds (no triangles)")
    ap.add_argument("--fail-mm", type=float, default=10.0, help="a mean landmark error over this is a failure")
    args = ap.parse_args(argv)
    from facefit.pipeline.executors import run_batch

    ids = sorted(p.name for p in (Path(args.db) / "scans").iterdir())
    ids = ids[: args.limit] if args.limit else ids
    rows = {}
    for pieces in (0, args.pieces):
        tasks = [{"db": args.db, "scan": s, "pieces": pieces, "seed": args.seed, "cloud": args.cloud} for s in ids]
        out = run_batch(fit_one, tasks, workers=args.workers, desc=f"junk {pieces}")
        rows[pieces] = [(t["scan"], r, e) for t, r, e in out]
    print(f"{len(ids)} scans of {args.db}{' as point clouds' if args.cloud else ''}, automatic fits")
    print("| junk patches | landmarks mean mm | worst scan mm | failed |")
    print("|---|---|---|---|")
    for pieces, res in rows.items():
        mean, worst, failed, errors = fit_summary(res, args.fail_mm)
        print(f"| {pieces} | {mean} | {worst} | {failed} |")
        print(errors, end="")
    return 0


def fit_summary(res: list[tuple], fail_mm: float) -> tuple[str, str, str, str]:
    """Table cells of a batch of automatic fits, res [(scan, row {"landmarks_mm": ...} or None, error)]:
    (mean landmark error of the fits that did not fail, worst scan's, failures "k (ids)", one line per
    error)."""
    done = [r["landmarks_mm"] for _, r, _ in res if r is not None]
    failed = [s for s, r, _ in res if r is None or r["landmarks_mm"] > fail_mm]
    ok_mm = [m for m in done if m <= fail_mm]
    mean = f"{np.mean(ok_mm):.2f}" if ok_mm else "-"
    worst = f"{max(done):.2f}" if done else "-"
    errors = "".join(f"  {s}: {e}\n" for s, r, e in res if r is None)
    return mean, worst, f"{len(failed)}{' (' + ', '.join(failed) + ')' if failed else ''}", errors


if __name__ == "__main__":
    sys.exit(main())
