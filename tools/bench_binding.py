#!/usr/bin/env python
"""Binding on real and faceted scans: the bound fraction of the visible face and the scan-to-fit
distance of the real scan james and of simulated scans, each as scanned and as faceted variants
(the kind of mesh a scanner's export or a re-meshing gives), fitted automatically and with given points.

    python tools/bench_binding.py --james ../shared/real-scans/james [--db WORK/db_ood --scans s0000 s0001]
        [--hair-from-colour on|off] [--extra-config my.toml] [--json out.json]
    python tools/bench_binding.py --hair-volume WORK/db_hair --scans s0000 s0002 --variants scanned \
        [--extra-config hair_off.toml]

--hair-volume DB: made (once, reused) with `[synth] hair_volume_share = 1.0` (every subject with hair
volume in place of a cap, facefit.synth.hair) as `facefit make-db --out DB --n 4`; its scans are then
the simulated subjects, and the skull under the hair is measured: the fit's vertices of the scalp region
(truth head vertices under more than 3 mm of hair, synth.hair.hair_thickness) against the truth head,
the median and 90th percentile of their distance to its surface and their mean signed offset along its
normals (+: outside the skull, towards the hair).

Variants (facefit.register.decimate's own subdivision and quadric decimation):
* `scanned`: the scan as it is;
* `faceted`: midpoint-subdivided until its edges are under 1.3 mm: the same flat triangles, re-sampled
  (every point lies on a facet of the scan; a scan finer than 1.3 mm is first decimated to 3.9 mm facets);
* `decimated 1.3 mm`: a subdivided copy (james: to 1.1 mm edges) decimated by quadric error to about
  1.3 mm edges (uv from the nearest input vertex);
* `unwelded`: every triangle with its own three vertices (a flat-shaded export; the cleanup welds them);
* `decimated 4 mm`: quadric-decimated to about 4 mm edges (a coarse scan like james's, where roughness
  cannot be measured).

Measured per fit: report.json's face_bound_fraction (the inner face) and visible_face_bound_fraction
(facefit.register.fit.visible_face_vertices), the scan-to-fit median over the scan within 90 mm of the
fitted nose tip, the crisp landmarks' mean error against the markup (james) or the truth (simulated),
the vertices unbound as hair or clothing, report.json's scan_noise (the scan's own noise estimated from
its points over the visible face, sigma and the median distance it alone puts a point off a surface,
and the scan-to-fit median there; the target: that median within 0.1 mm of the noise's; "<=" where the
estimate is only an upper bound on the noise, roughness.NoiseEstimate.upper_bound). Given points: james's 8 markup points (bench_ood's mapping);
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


VARIANTS = {"scanned": lambda s: s, "faceted": faceted, "decimated 1.3 mm": decimated, "unwelded": unwelded,
            "decimated 4 mm": lambda s: decimated(s, 4.0)}


def scalp_truth(db: Path, sid: str, head, cfg) -> tuple[np.ndarray, np.ndarray] | None:
    """The scalp region of a simulated subject with hair volume: ((n,) bool the truth head's vertices under
    more than 3 mm of hair, (n, 3) the truth head in the scan frame), or None without hair volume."""
    from facefit.io import read_mesh
    from facefit.mesh import apply_transform
    from facefit.synth import albedo as alb
    from facefit.synth.hair import _ear_base_vertices, hair_thickness, has_hair_volume
    from facefit.synth.population import subject_base_vertices

    params = json.loads((db / "truth" / sid / "subject.json").read_text())
    if not has_hair_volume(params):
        return None
    T = np.asarray(json.loads((db / "truth" / sid / "pose.json").read_text())["scan_from_subject"])
    truth = read_mesh(db / "truth" / sid / "head.ply").vertices
    base = subject_base_vertices(params, cfg["synth"])
    hv = head.from_base(base)
    if np.abs(apply_transform(T, hv) - truth).max() > 0.01:  # another population's configuration
        return None
    s = cfg["synth"]
    th = hair_thickness(hv, alb.eye_centers(base), params, base[_ear_base_vertices()], s["hair_volume_clumps"],
                        s["hair_volume_ear_clear_mm"])
    return th > 3.0, truth


def skull_error(fit_vertices: np.ndarray, scalp: np.ndarray, truth: np.ndarray, faces: np.ndarray) -> dict:
    """The fit's scalp vertices (fit_vertices (n, 3), scalp (n,) bool) against the truth head (n, 3): median
    and 90th percentile distance to its surface (mm), and mean signed offset along its normals."""
    from bench_register import surface_distance

    from facefit.mesh import vertex_normals

    d = surface_distance(fit_vertices[scalp], truth, faces)
    signed = ((fit_vertices[scalp] - truth[scalp]) * vertex_normals(truth, faces)[scalp]).sum(1)
    return {"skull_median_mm": float(np.median(d)), "skull_p90_mm": float(np.quantile(d, 0.9)),
            "skull_signed_mm": float(signed.mean()), "scalp_vertices": int(scalp.sum())}


def measure(scan, reference: dict, given: dict | None, cfg, head, scalp=None) -> dict:
    """One fit of scan and its figures; reference {name: (3,)} the markup or truth landmarks; scalp: a
    hair-volume subject's (mask, truth head) (scalp_truth) for the skull error under the hair."""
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
    noise = r.get("scan_noise") or {}
    # an upper bound on the noise (a coarse or faceted scan) is printed as one: "<=" and the excess ">="
    bound = bool(noise.get("upper_bound"))
    extra = {"noise_sigma_mm": noise.get("sigma_at_most_mm" if bound else "sigma_mm"),
             "noise_median_mm": noise.get("median_abs_at_most_mm" if bound else "median_abs_mm"),
             "noise_upper_bound": bound, "face_scan_to_fit_median_mm": noise.get("scan_to_fit_median_mm"),
             "noise_excess_mm": noise.get("excess_at_least_mm" if bound else "excess_mm"),
             "hair_rough": (r.get("hair") or {}).get("rough"), "hair_colour": (r.get("hair") or {}).get("colour")}
    if scalp is not None:
        extra.update(skull_error(res.vertices, scalp[0], scalp[1], head.faces))
    return {**extra, "edge_mm": float(sampled_median_edge(scan.vertices, scan.faces)), "scan_vertices": scan.n_vertices,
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
    ap.add_argument("--scans", nargs="*", default=[], help="scan ids of --db (or --hair-volume)")
    ap.add_argument("--hair-volume", type=Path, help="a make-db database of subjects with hair volume (instead of --db)")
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
        subjects.append(("james", scan, mark, {n: mark[n] for n in bench_ood.GIVEN_NAMES}, None))
    db = a.hair_volume or a.db
    for sid in a.scans:
        scan, _ = read_scan(db / "scans" / sid / "scan.obj", units="mm")
        tl, _ = read_landmarks(db / "truth" / sid / "landmarks.json")
        tl = {k: np.asarray(v, np.float64) for k, v in tl.items()}
        given = bench_ood.noisy_given(tl, bench_ood.GIVEN_NAMES, 1.0, np.random.default_rng(0), scan)
        subjects.append((sid, scan, tl, given, scalp_truth(db, sid, head, load_config())))
    rows = []
    for name, scan, ref, given, scalp in subjects:
        for v in a.variants:
            mesh = VARIANTS[v](scan)
            for mode in a.modes:
                m = measure(mesh, ref, given if mode == "given" else None, cfg, head, scalp)
                rows.append({"scan": name, "variant": v, "mode": mode, **m})
                print(f"bench_binding: {name} {v} {mode}: {m}", file=sys.stderr, flush=True)
    def f(x, fmt=".2f"):
        return "-" if x is None else format(x, fmt)

    print("| scan | variant | mode | edge mm | inner face bound | visible face bound | scan-to-fit median mm | crisp 10 mm "
          "| hair/clothing unbound (colour test) | hair rough / colour (register.hair) | noise sd est. mm | noise median mm "
          "| face scan-to-fit median mm | excess mm | skull under hair median / p90 / signed mm |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['scan']} | {r['variant']} | {r['mode']} | failed: {r['error']} |||||||||||| ")
            continue
        le, ge = ("<= ", ">= ") if r["noise_upper_bound"] else ("", "")
        skull = (f"{r['skull_median_mm']:.2f} / {r['skull_p90_mm']:.2f} / {r['skull_signed_mm']:+.2f}"
                 if "skull_median_mm" in r else "-")
        print(f"| {r['scan']} | {r['variant']} | {r['mode']} | {r['edge_mm']:.2f} | {r['face_bound']:.3f} | "
              f"{r['visible_bound']:.3f} | {r['scan_to_fit_median_mm']:.2f} | {r['crisp_mm']:.2f} | {r['hair_unbound']} | "
              f"{f(r['hair_rough'], 'd')} / {f(r['hair_colour'], 'd')} | {le}{f(r['noise_sigma_mm'], '.3f')} | "
              f"{le}{f(r['noise_median_mm'], '.3f')} | {f(r['face_scan_to_fit_median_mm'], '.3f')} | "
              f"{ge}{f(r['noise_excess_mm'], '+.3f')} | {skull} |")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
