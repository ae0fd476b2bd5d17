#!/usr/bin/env python
"""Binding on real and faceted scans: the bound fraction of the visible face and the scan-to-fit
distance of the real scan james and of simulated scans, each as scanned and as faceted variants
(the kind of mesh a scanner's export or a re-meshing gives), fitted automatically and with given points.

    python tools/bench_binding.py --james ../shared/real-scans/james [--db WORK/db_ood --scans s0000 s0001]
        [--hair-from-colour on|off] [--extra-config my.toml] [--json out.json]

Variants (facefit.register.decimate's own subdivision and quadric decimation):
* `scanned`: the scan as it is;
* `faceted`: midpoint-subdivided until its edges are under 1.3 mm: the same flat triangles, re-sampled
  (every point lies on a facet of the scan; a scan finer than 1.3 mm is first decimated to 3.9 mm facets);
* `decimated 1.3 mm`: a subdivided copy (james: to 1.1 mm edges) decimated by quadric error to about
  1.3 mm edges (uv from the nearest input vertex);
* `unwelded`: every triangle with its own three vertices (a flat-shaded export; the cleanup welds them).

Measured per fit: report.json's face_bound_fraction (the inner face) and visible_face_bound_fraction
(facefit.register.fit.visible_face_vertices), the scan-to-fit median over the scan within 90 mm of the
fitted nose tip, the crisp landmarks' mean error against the markup (james) or the truth (simulated),
the vertices unbound as hair or clothing. Given points: james's 8 markup points (bench_ood's mapping);
a simulated scan's truth with 1 mm RMS of noise, snapped to the scan (bench_ood.noisy_given).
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

TARGET_EDGE_MM = 1.3


def faceted(scan, edge_mm: float = TARGET_EDGE_MM):
    """The scan midpoint-subdivided until its median edge is under edge_mm (flat facets re-sampled); a
    scan finer than that is first decimated to facets of 3 x edge_mm."""
    from facefit.mesh import Mesh, sampled_median_edge
    from facefit.register.decimate import quadric_decimate, subdivide_midpoint

    edge = sampled_median_edge(scan.vertices, scan.faces)
    if edge < edge_mm:
        scan = quadric_decimate(scan, max(100, int(scan.n_vertices * (edge / (3 * edge_mm)) ** 2))).copy(texture=scan.texture)
        edge = sampled_median_edge(scan.vertices, scan.faces)
    times = max(0, int(np.ceil(np.log2(edge / edge_mm))))
    V, F, T = subdivide_midpoint(scan.vertices, scan.faces, scan.uv, times)
    return Mesh(V, F, uv=T, texture=scan.texture)


def decimated(scan, edge_mm: float = TARGET_EDGE_MM):
    """A copy of scan with median edges about edge_mm: subdivided under it first when coarser, then
    quadric-decimated to the vertex count of a surface of that spacing."""
    from facefit.mesh import sampled_median_edge
    from facefit.register.decimate import quadric_decimate

    fine = faceted(scan, 0.85 * edge_mm) if sampled_median_edge(scan.vertices, scan.faces) > edge_mm else scan
    edge = sampled_median_edge(fine.vertices, fine.faces)
    out = quadric_decimate(fine, max(100, int(fine.n_vertices * (edge / edge_mm) ** 2)))
    out.texture = scan.texture
    return out


def unwelded(scan):
    """Every triangle with its own three vertices (and their uv)."""
    from facefit.mesh import Mesh

    idx = scan.faces.ravel()
    return Mesh(scan.vertices[idx], np.arange(len(idx)).reshape(-1, 3),
                uv=None if scan.uv is None else scan.uv[idx], texture=scan.texture)


VARIANTS = {"scanned": lambda s: s, "faceted": faceted, "decimated 1.3 mm": decimated, "unwelded": unwelded}


def measure(scan, reference: dict, given: dict | None, cfg, head) -> dict:
    """One fit of scan and its figures; reference {name: (3,)} the markup or truth landmarks."""
    from bench_ood import CRISP
    from bench_register import surface_distance

    from facefit.mesh import sampled_median_edge
    from facefit.register.fit import fit_scan

    t0 = time.perf_counter()
    try:
        res = fit_scan(scan, landmarks=given, cfg=cfg)
    except Exception as exc:  # a failed fit is a result
        return {"error": f"{type(exc).__name__}: {exc}"}
    seconds = time.perf_counter() - t0
    near = np.linalg.norm(scan.vertices - res.landmarks["prn"], axis=1) < 90.0
    s2f = surface_distance(scan.vertices[near], res.vertices, head.faces)
    r = res.report
    return {"edge_mm": float(sampled_median_edge(scan.vertices, scan.faces)), "scan_vertices": scan.n_vertices,
            "face_bound": float(r["face_bound_fraction"]), "visible_bound": float(r["visible_face_bound_fraction"]),
            "visible_vertices": int(r["visible_face_vertices"]), "scan_to_fit_median_mm": float(np.median(s2f)),
            "crisp_mm": float(np.mean([np.linalg.norm(res.landmarks[n] - reference[n]) for n in CRISP if n in reference])),
            "hair_unbound": int((r.get("hair_unbound") or {}).get("unbound", 0)), "seconds": seconds}


def main(argv=None) -> int:
    import bench_ood

    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.io import read_landmarks, read_scan

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--james", type=Path, help="the real scan's folder (james.obj, james.ljson)")
    ap.add_argument("--db", type=Path, help="a make-db database (scans/, truth/) for simulated scans")
    ap.add_argument("--scans", nargs="*", default=[], help="scan ids of --db")
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    ap.add_argument("--modes", nargs="+", choices=["auto", "given"], default=["auto", "given"])
    ap.add_argument("--extra-config", type=Path, help="a TOML overlay for every fit")
    ap.add_argument("--hair-from-colour", choices=["on", "off"], help="[register.local] hair_from_colour for every "
                    "fit (default: the configuration's)")
    ap.add_argument("--json", type=Path, help="every figure")
    a = ap.parse_args(argv)
    cfg = load_config(a.extra_config) if a.extra_config else load_config()
    if a.hair_from_colour:
        cfg["register"]["local"]["hair_from_colour"] = a.hair_from_colour == "on"
    head = load_generic_head()
    subjects = []
    if a.james:
        scan, _ = read_scan(a.james / "james.obj", units="mm")
        pts = np.asarray(json.loads((a.james / "james.ljson").read_text())["groups"]["LJSON"]["landmarks"]["points"])
        mark, _ = bench_ood.markup_landmarks(pts)
        subjects.append(("james", scan, mark, {n: mark[n] for n in bench_ood.GIVEN_NAMES}))
    for sid in a.scans:
        scan, _ = read_scan(a.db / "scans" / sid / "scan.obj", units="mm")
        tl, _ = read_landmarks(a.db / "truth" / sid / "landmarks.json")
        tl = {k: np.asarray(v, np.float64) for k, v in tl.items()}
        given = bench_ood.noisy_given(tl, bench_ood.GIVEN_NAMES, 1.0, np.random.default_rng(0), scan)
        subjects.append((sid, scan, tl, given))
    rows = []
    for name, scan, ref, given in subjects:
        for v in a.variants:
            mesh = VARIANTS[v](scan)
            for mode in a.modes:
                m = measure(mesh, ref, given if mode == "given" else None, cfg, head)
                rows.append({"scan": name, "variant": v, "mode": mode, **m})
                print(f"bench_binding: {name} {v} {mode}: {m}", file=sys.stderr, flush=True)
    print("| scan | variant | mode | edge mm | inner face bound | visible face bound | scan-to-fit median mm | crisp 10 mm | hair/clothing unbound |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['scan']} | {r['variant']} | {r['mode']} | failed: {r['error']} |||||| ")
            continue
        print(f"| {r['scan']} | {r['variant']} | {r['mode']} | {r['edge_mm']:.2f} | {r['face_bound']:.3f} | "
              f"{r['visible_bound']:.3f} | {r['scan_to_fit_median_mm']:.2f} | {r['crisp_mm']:.2f} | {r['hair_unbound']} |")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
