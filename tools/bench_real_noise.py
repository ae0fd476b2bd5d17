#!/usr/bin/env python
"""The scan-noise target on the real scan: "scan-to-fit median within 0.1 mm of the scan's own noise",
made measurable by adding known noise to james.

james (../shared/real-scans/james) is a decimated mesh with 4.3 mm facets: its own noise cannot be told
from its facets (report.json scan_noise says so: an upper bound). Here it is midpoint-subdivided
(facefit.register.decimate.subdivide_midpoint, --times rounds: 1.1 mm edges on the same flat facets, a
surface with no noise at all) and each vertex moved along its normal by Gaussian noise of sd sigma
(--sigmas). Each copy is fitted automatically (with the default configuration or --extra-config) and
measured:

* the estimator (report.json scan_noise): its sigma (or its upper bound) against the sigma added;
* the scan-to-fit median over the face (scan_noise.scan_to_fit_median_mm) and its excess over the
  median distance the noise alone puts a point off a surface (0.674 sigma): the target;
* whether the fit follows the surface or the noise: the median distance to the noise-free copy's
  surface of the fit's bound inner-face vertices, against that of the noisy scan's own points near the
  face (a fit on the surface stays near 0, one on the noise near the scan's figure);
* the crisp 10 landmarks against james's markup, and how far they moved from the noise-free copy's fit.

    python tools/bench_real_noise.py --james ../shared/real-scans/james [--sigmas 0 0.05 0.1 0.2 0.3]
        [--seeds 0 1 2] [--times 2] [--raw] [--extra-config my.toml] [--json out.json]

--raw also fits the scan as it is (4.3 mm facets). --seeds: one noise draw per seed and sigma (the
spread of the crisp 10 across draws is printed after the table). Printed: a markdown table.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / "tools"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))


def noisy_copy(vertices: np.ndarray, faces: np.ndarray, sigma: float, seed: int = 0) -> np.ndarray:
    """(n, 3) the vertices (n, 3) moved along their normals (of faces (m, 3)) by N(0, sigma^2) each."""
    from facefit.mesh import vertex_normals

    n = vertex_normals(vertices, faces)
    return vertices + sigma * np.random.default_rng(seed).standard_normal((len(vertices), 1)) * n


def surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(k,) distance (mm) of points (k, 3) to the triangle surface (vertices (n, 3), faces (m, 3))."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32))
    return scene.compute_distance(o3d.core.Tensor(np.ascontiguousarray(points, np.float32))).numpy().astype(np.float64)


def measure(scan, cfg, markup: dict, clean_vertices: np.ndarray | None, clean_faces: np.ndarray | None,
            clean_landmarks: dict | None, head) -> dict:
    """One automatic fit of scan and its figures (module docstring); markup {name: (3,)} james's markup
    points as model landmarks; clean_*: the noise-free copy and its fit's landmarks (None for the
    noise-free copy itself)."""
    from bench_ood import CRISP

    from facefit.register.fit import fit_scan
    from facefit.register.rigid import inner_face_vertices

    t0 = time.process_time()
    res = fit_scan(scan, landmarks=None, cfg=cfg)
    r = res.report
    noise = r.get("scan_noise") or {}
    crisp = [n for n in CRISP if n in markup]
    out = {"cpu_s": time.process_time() - t0, "upper_bound": noise.get("upper_bound"),
           "sigma_est_mm": noise.get("sigma_mm", noise.get("sigma_at_most_mm")),
           "scale_ratio": noise.get("scale_ratio"),
           "face_scan_to_fit_median_mm": noise.get("scan_to_fit_median_mm"),
           "excess_mm": noise.get("excess_mm", noise.get("excess_at_least_mm")),
           "visible_bound": float(r["visible_face_bound_fraction"]), "landmarks": res.landmarks,
           "crisp_mm": float(np.mean([np.linalg.norm(res.landmarks[n] - markup[n]) for n in crisp]))}
    if clean_vertices is not None:
        face = inner_face_vertices(head) & np.asarray(res.bound, bool)
        out["fit_to_clean_surface_mm"] = float(np.median(surface_distance(res.vertices[face], clean_vertices, clean_faces)))
        near = np.linalg.norm(scan.vertices - res.landmarks["prn"], axis=1) < 60.0
        out["scan_to_clean_surface_mm"] = float(np.median(surface_distance(scan.vertices[near], clean_vertices, clean_faces)))
    if clean_landmarks is not None:
        out["crisp_moved_mm"] = float(np.mean([np.linalg.norm(res.landmarks[n] - clean_landmarks[n]) for n in CRISP]))
    return out


def main(argv=None) -> int:
    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.io import read_scan
    from facefit.mesh import Mesh, sampled_median_edge
    from facefit.register.decimate import subdivide_midpoint

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--james", type=Path, required=True, help="the real scan's folder (james.obj)")
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 0.05, 0.1, 0.2, 0.3],
                    help="sd of the noise added along the normals, mm (0: the subdivided copy as it is)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="noise draws (noisy_copy seeds) per sigma")
    ap.add_argument("--times", type=int, default=2, help="midpoint subdivision rounds (2: 4.3 -> 1.1 mm edges)")
    ap.add_argument("--raw", action="store_true", help="also fit the scan as it is")
    ap.add_argument("--extra-config", type=Path, help="a TOML overlay for every fit")
    ap.add_argument("--json", type=Path, help="every figure")
    a = ap.parse_args(argv)
    import bench_ood
    cfg = load_config(a.extra_config) if a.extra_config else load_config()
    head = load_generic_head()
    scan, _ = read_scan(a.james / "james.obj", units="mm")
    pts = np.asarray(json.loads((a.james / "james.ljson").read_text())["groups"]["LJSON"]["landmarks"]["points"])
    markup, _ = bench_ood.markup_landmarks(pts)
    rows = []
    if a.raw:
        m = measure(scan, cfg, markup, None, None, None, head)
        rows.append({"copy": "as scanned", "sigma_mm": None, "edge_mm": sampled_median_edge(scan.vertices, scan.faces), **m})
    V, F, T = subdivide_midpoint(scan.vertices, scan.faces, scan.uv, a.times)
    clean_lm = None
    for sigma in sorted(a.sigmas):
        for seed in (a.seeds if sigma > 0 else [None]):
            Vn = noisy_copy(V, F, sigma, seed) if sigma > 0 else V
            copy = Mesh(Vn, F, uv=T, texture=scan.texture)
            m = measure(copy, cfg, markup, V, F, clean_lm, head)
            if sigma == 0:
                clean_lm = m["landmarks"]
            name = f"subdivided x{a.times}" + ("" if seed is None or len(a.seeds) == 1 else f", seed {seed}")
            rows.append({"copy": name, "sigma_mm": sigma, "seed": seed, "edge_mm": sampled_median_edge(Vn, F), **m})
            print(f"bench_real_noise: sigma {sigma} seed {seed}: { {k: v for k, v in m.items() if k != 'landmarks'} }",
                  file=sys.stderr, flush=True)

    def f(x, fmt=".3f"):
        return "-" if x is None else format(x, fmt)

    print("| copy | noise added (sd) mm | edge mm | estimate mm | kind | scale ratio | face scan-to-fit median mm "
          "| excess over 0.674 x estimate mm | excess over 0.674 x added sd mm | scan to the noise-free surface mm "
          "| fit to the noise-free surface mm | crisp 10 vs markup mm | crisp 10 moved mm | visible face bound | cpu s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        kind = "-" if r["upper_bound"] is None else ("upper bound" if r["upper_bound"] else "measurement")
        excess = r["excess_mm"]
        ex = "-" if excess is None else (f">= {excess:+.3f}" if r["upper_bound"] else f"{excess:+.3f}")
        s2f = r["face_scan_to_fit_median_mm"]
        true_ex = None if (r["sigma_mm"] is None or s2f is None) else s2f - 0.6744897501960817 * r["sigma_mm"]
        print(f"| {r['copy']} | {f(r['sigma_mm'], '.2f')} | {r['edge_mm']:.2f} | "
              f"{'<= ' if r['upper_bound'] else ''}{f(r['sigma_est_mm'])} | {kind} | {f(r['scale_ratio'], '.2f')} | "
              f"{f(s2f)} | {ex} | {f(true_ex, '+.3f')} | {f(r.get('scan_to_clean_surface_mm'))} | "
              f"{f(r.get('fit_to_clean_surface_mm'))} | {r['crisp_mm']:.2f} | {f(r.get('crisp_moved_mm'), '.2f')} | "
              f"{r['visible_bound']:.3f} | {r['cpu_s']:.1f} |")
    noisy = [r for r in rows if r["sigma_mm"]]
    if len(noisy) > 1:
        crisp = np.array([r["crisp_mm"] for r in noisy])
        vis = np.array([r["visible_bound"] for r in noisy])
        print(f"\nnoisy draws: {len(noisy)}; crisp 10 vs markup mm: mean {crisp.mean():.2f}, sd {crisp.std():.2f}, "
              f"range {crisp.min():.2f}-{crisp.max():.2f}; visible face bound: mean {vis.mean():.3f}, "
              f"min {vis.min():.3f}")
    if a.json:
        from facefit.pipeline.cache import atomic_write_json

        atomic_write_json(a.json, [{k: v for k, v in r.items() if k != "landmarks"} for r in rows])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
