#!/usr/bin/env python
"""The scan-noise estimator (facefit.register.roughness.estimate_noise) against simulated scans whose
noise is known: the same subjects scanned without range noise and with it.

    FACEFIT_CONFIG=noise_0.0.toml facefit make-db --out WORK/db_cylindrical_0.0 --n 2 --scanner cylindrical
    FACEFIT_CONFIG=noise_0.3.toml facefit make-db --out WORK/db_cylindrical_0.3 --n 2 --scanner cylindrical
    python tools/bench_scan_noise.py --clean WORK/db_cylindrical_0.0 --noisy WORK/db_cylindrical_0.3 [...]

(noise_S.toml: `[scanner] depth_noise_mm = [S, S]` and the same under `[scanner.structured_light]`.) The
same seed gives the same poses, dropouts and grid, so the noisy scan's points differ from the clean
scan's by the noise alone: its truth along the surface normal is the RMS distance of the noisy scan's
points to the clean scan's surface, over the face (scan points within 70 mm of the true nose tip).
Printed per scan: the configured range sd (along the ray), that truth, the estimate on the noisy scan and
on the clean one (the estimator's floor: the surface's own departure from a quadric at the scan's spacing).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def face_points(scan_vertices: np.ndarray, prn: np.ndarray, radius_mm: float = 70.0) -> np.ndarray:
    """(k,) indices of the scan vertices (n, 3) within radius_mm of the nose tip prn (3,)."""
    return np.flatnonzero(np.linalg.norm(scan_vertices - prn, axis=1) < radius_mm)


def true_normal_noise(noisy: np.ndarray, clean_vertices: np.ndarray, clean_faces: np.ndarray) -> float:
    """RMS distance (mm) of points noisy (k, 3) to the clean triangle surface."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.ascontiguousarray(clean_vertices, np.float32), np.ascontiguousarray(clean_faces, np.uint32))
    d = scene.compute_distance(o3d.core.Tensor(np.ascontiguousarray(noisy, np.float32))).numpy().astype(np.float64)
    return float(np.sqrt(np.mean(d * d)))


def main(argv=None) -> int:
    from facefit.config import load_config, section
    from facefit.io import read_landmarks, read_scan
    from facefit.mesh import sampled_median_edge
    from facefit.register.hair_config import NoiseConfig
    from facefit.register.roughness import estimate_noise

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clean", type=Path, required=True, help="a make-db database scanned without range noise")
    ap.add_argument("--noisy", type=Path, nargs="+", required=True, help="the same subjects with range noise")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    nc = section(load_config(), "register.noise", NoiseConfig)
    rows = []
    for db in a.noisy:
        for sdir in sorted((db / "scans").iterdir()):
            sid = sdir.name
            noisy, _ = read_scan(sdir / "scan.obj", units="mm")
            clean, _ = read_scan(a.clean / "scans" / sid / "scan.obj", units="mm")
            tl, _ = read_landmarks(db / "truth" / sid / "landmarks.json")
            meta = json.loads((db / "truth" / sid / "subject.json").read_text())
            on = face_points(noisy.vertices, np.asarray(tl["prn"], np.float64))
            on_c = face_points(clean.vertices, np.asarray(tl["prn"], np.float64))
            spacing = sampled_median_edge(noisy.vertices, noisy.faces)
            est = estimate_noise(noisy.vertices, noisy.vertices[on], nc.neighbours, spacing, nc.max_points)
            floor = estimate_noise(clean.vertices, clean.vertices[on_c], nc.neighbours, spacing, nc.max_points)
            truth = true_normal_noise(noisy.vertices[on], clean.vertices, clean.faces)
            cfg_path = db.name
            rows.append({"db": cfg_path, "scan": sid, "subject": meta["id"], "spacing_mm": spacing,
                         "true_normal_sd_mm": truth, "estimate_mm": est.sigma_mm, "clean_estimate_mm": floor.sigma_mm,
                         "ratio": est.sigma_mm / truth if truth > 0 else float("nan")})
            print(f"bench_scan_noise: {rows[-1]}", file=sys.stderr, flush=True)
    print("| database | scan | edge mm | true noise along the normal, sd mm | estimate mm | estimate / truth | estimate on the clean scan mm |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['db']} | {r['scan']} | {r['spacing_mm']:.2f} | {r['true_normal_sd_mm']:.3f} | {r['estimate_mm']:.3f} | "
              f"{r['ratio']:.2f} | {r['clean_estimate_mm']:.3f} |")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
