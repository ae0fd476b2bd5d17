#!/usr/bin/env python
"""The geometric detectors (facefit/register/shape_evidence.py) measured alone, before they shape a fit.

For the first --n scans of a simulated database: the automatic fit with the geometric evidence off
gives the frame (its similarity) and the prior's points (its landmarks); the detectors then run on the
scan and on the TRUE surface (truth/<id>/head.ply, the "oracle": what the detector's definition gives
where the scan has no noise and no sampling), and each is compared with the truth landmark, as is the
fit's own landmark (prn's truth: Farkas' pronasale on the true surface, as tools/bench_ood.py's). A
detector is worth using only where its oracle error is well under the fit's.

    python tools/bench_shape_evidence.py --db WORK/db_ood --config WORK/ood.toml --n 12

Prints per landmark the mean error and bias (head frame: x the subject's left, y up, z forward) of
the fit, the detector on the scan and the oracle, and the step's time on the scan. With --fits, each
scan is also fitted with the step on, textured and with its texture removed (the fit with it off and
its texture is the one above): the crisp-10 landmarks' errors of the four fits. With --pitch-sweep
DEG ..., no fit: the nose tip's definition alone on the true surfaces (the true pose, the highest vertex
within 8 mm of the truth prn along forward tilted down by each DEG), against the truth vertex:

    python tools/bench_shape_evidence.py --db CAL --n 10 --pitch-sweep 0 8 16 20
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    import trimesh
    from tqdm import tqdm

    from facefit.config import load_config, section
    from facefit.errors import check
    from facefit.generic import load_generic_head
    from facefit.io import read_landmarks, read_scan
    from facefit.mesh import Mesh, apply_transform
    from facefit.register.config import ShapeEvidenceConfig
    from facefit.register.fit import fit_scan
    from facefit.register.shape_evidence import SHAPE_NAMES, shape_evidence

    sys.path.insert(0, str(REPO / "tools"))
    from facefit.synth.make_db import anatomical_pronasale

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--db", type=Path, required=True, help="a facefit make-db database (scans/, truth/)")
    p.add_argument("--config", type=Path, help="a TOML overlay for the fits (e.g. bench_ood.py's WORK/ood.toml)")
    p.add_argument("--n", type=int, default=12, help="the first N scans")
    p.add_argument("--json", type=Path, help="every per-scan error")
    p.add_argument("--oracle-edge-mm", type=float, default=0.5, help="the true surface's edges are split to this")
    p.add_argument("--fits", action="store_true", help="also fit with the step on, and both without the texture")
    p.add_argument("--pitch-sweep", type=float, nargs="+", metavar="DEG",
                   help="only the nose tip's definition on the true surfaces, for each pitch (no fits)")
    a = p.parse_args(argv)
    check((a.db / "scans").is_dir() and (a.db / "truth").is_dir(), f"{a.db} is no database (no scans/ or truth/): "
          "make one with facefit make-db")
    cfg = load_config(a.config) if a.config else load_config()
    sc = section(cfg, "register.shape_evidence", ShapeEvidenceConfig)
    off = copy.deepcopy(cfg)
    off["register"]["shape_evidence"]["enabled"] = False
    head = load_generic_head()
    lm = head.points("landmarks")
    errors: dict = {}
    seconds = []
    crisp = ("en_l", "en_r", "ex_l", "ex_r", "prn", "sn", "ch_l", "ch_r", "ls", "li")
    fits: dict = {}
    ids = sorted(q.name for q in (a.db / "scans").iterdir() if q.is_dir())[: a.n]
    if a.pitch_sweep:
        return pitch_sweep(a.db, ids, a.pitch_sweep)
    for sid in tqdm(ids, desc="bench_shape_evidence", file=sys.stderr):
        scan, _ = read_scan(a.db / "scans" / sid / "scan.obj", units="mm")
        truth, _ = read_scan(a.db / "truth" / sid / "head.ply", units="mm")
        truth_vertices = truth.vertices
        # the true surface split to 0.5 mm edges: a window needs samples (an extreme along a direction
        # of a flat-faceted surface stays at a vertex, so the split changes no answer)
        tv, tf = trimesh.remesh.subdivide_to_size(truth.vertices, truth.faces, a.oracle_edge_mm)
        truth = Mesh(np.asarray(tv), np.asarray(tf, np.int64))
        tl, _ = read_landmarks(a.db / "truth" / sid / "landmarks.json")
        # the nose tip's truth: Farkas' pronasale on the true surface (the truth vertex lies 2.6-3.4 mm lower)
        tl["prn"] = anatomical_pronasale(truth_vertices, head.faces, lm["prn"], head)
        res = fit_scan(scan, cfg=off)
        S = np.asarray(res.scan_from_head)
        R = S[:3, :3] / np.cbrt(np.linalg.det(S[:3, :3]))  # scan -> head-frame rotation for the biases
        for kind, mesh in (("scan", scan), ("oracle", truth)):
            t0 = time.perf_counter()
            _, dets = shape_evidence(mesh, S, res.vertices, head, sc)
            if kind == "scan":
                seconds.append(time.perf_counter() - t0)
            for d in dets:
                if d.point is not None:
                    q = apply_transform(S, d.point[None])[0]
                    errors.setdefault((d.name, kind), []).append(((q - tl[d.name]) @ R).tolist())
        for n in SHAPE_NAMES:
            errors.setdefault((n, "fit"), []).append(((res.vertices[lm[n]] - tl[n]) @ R).tolist())
        if a.fits:
            bare = Mesh(scan.vertices, scan.faces)  # no uv, no texture: no colour evidence
            runs = {"off, textured": res, "on, textured": fit_scan(scan, cfg=cfg),
                    "off, untextured": fit_scan(bare, cfg=off), "on, untextured": fit_scan(bare, cfg=cfg)}
            for k, r in runs.items():
                fits.setdefault(k, []).append({n: float(np.linalg.norm(r.landmarks[n] - tl[n])) for n in crisp}
                                              | {"sources": r.report["feature_points"]["sources"]})
    print(f"# geometric detectors alone: {a.db} (first {len(ids)} scans), overlay {a.config}\n")
    print("| landmark | fit (prior + colour) mean mm | bias (x, y, z) | detector on the scan | bias | oracle (true surface) | bias |")
    print("|---|---|---|---|---|---|---|")
    for n in SHAPE_NAMES:
        cells = []
        for kind in ("fit", "scan", "oracle"):
            e = np.array(errors.get((n, kind), np.zeros((0, 3))))
            cells += [f"{np.linalg.norm(e, axis=1).mean():.2f} ({len(e)})" if len(e) else "-",
                      "(" + ", ".join(f"{v:+.1f}" for v in e.mean(0)) + ")" if len(e) else "-"]
        print(f"| {n} | " + " | ".join(cells) + " |")
    print(f"\nthe step's time on the scan: median {np.median(seconds):.3f} s, max {np.max(seconds):.3f} s")
    if fits:
        print("\n| fit ([register.shape_evidence] enabled, texture) | prn | sn | crisp 10 mean mm | prn / sn from geometry |")
        print("|---|---|---|---|---|")
        for k, rows in fits.items():
            geo = [sum(r["sources"].get(n) in ("geometry", "colour+geometry") for r in rows) for n in ("prn", "sn")]
            print(f"| {k} | {np.mean([r['prn'] for r in rows]):.2f} | {np.mean([r['sn'] for r in rows]):.2f} | "
                  f"{np.mean([[r[n] for n in crisp] for r in rows]):.2f} | {geo[0]} / {geo[1]} of {len(rows)} |")
    if a.json:
        a.json.write_text(json.dumps({"detectors": {f"{n}/{k}": v for (n, k), v in errors.items()}, "fits": fits}))
    return 0


def pitch_sweep(db: Path, ids: list[str], pitches: list[float]) -> int:
    """Print, per pitch, the mean distance (and its height part) from the truth prn vertex to the true
    surface's highest vertex within 8 mm of it along forward tilted down by the pitch (true pose)."""
    from facefit.generic import load_generic_head
    from facefit.io import read_scan
    from facefit.mesh import apply_transform
    from facefit.register.shape_evidence import tip_direction

    prn = load_generic_head().points("landmarks")["prn"]
    err = {p: [] for p in pitches}
    for sid in ids:
        truth, _ = read_scan(db / "truth" / sid / "head.ply", units="mm")
        pose = np.asarray(json.loads((db / "truth" / sid / "pose.json").read_text())["scan_from_subject"])
        V = apply_transform(np.linalg.inv(pose), truth.vertices)  # the subject's own (MakeHuman) frame
        W = V[np.linalg.norm(V - V[prn], axis=1) < 8.0]
        for p in pitches:
            err[p].append(W[np.argmax(W @ tip_direction(p))] - V[prn])
    print(f"# the nose tip's definition on the true surfaces: {db} ({len(ids)} subjects)\n")
    print("| pitch (degrees below forward) | mean mm | mean height error mm |")
    print("|---|---|---|")
    for p in pitches:
        e = np.array(err[p])
        print(f"| {p:g} | {np.linalg.norm(e, axis=1).mean():.2f} | {e[:, 1].mean():+.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
