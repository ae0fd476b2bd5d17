#!/usr/bin/env python3
"""Ear textures: time per ear, and quality against the truth on simulated scans.

    python tools/bench_ears.py --db DB --fits FITS [--repeats 5]

DB: a `facefit make-db` database (scans/<id>/scan.obj; truth/<id>/head.ply the true head in the generic
topology and the scan's frame, truth/<id>/albedo.png its albedo); FITS/<id>: `facefit fit` outputs of its
scans (fitted here when missing). Three measures:
- time: ear_textures for both ears, median of --repeats, halved;
- placement: where the 2D ear fit (Eq. 16-19) puts each ear vertex in the colour image against where
  the true ear vertex projects (the same local 3D -> image map, fitted on the scan: 0.1-0.4 px rms), in
  mm (pixels divided by the map's mean pixels per mm), for each [texture.ears] variant;
- colour: the ear's faces sampled at 6 barycentric points each, the texture there against the true
  albedo (MakeHuman uv), mean |RGB| difference 0-255 after one gain per ear (the scan image is lit,
  the albedo is not), for the configured choice (auto) and forced to the scan's pixels or to the
  skin-tone ear."""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

BARY = np.array([[1, 1, 1], [4, 1, 1], [1, 4, 1], [1, 1, 4], [2, 2, 1], [1, 2, 2]], float)
BARY /= BARY.sum(1, keepdims=True)


def ear_colour_error(ear, head, albedo: np.ndarray) -> float:
    """Mean |RGB| error after one least-squares gain of an EarTexture against the true albedo."""
    from facefit.texture.binding import sample_image

    ours = 255 * sample_image(ear.image, np.einsum("bj,fjk->fbk", BARY, ear.face_uv).reshape(-1, 2))
    truth = 255 * sample_image(albedo, np.einsum("bj,fjk->fbk", BARY, head.face_uv[ear.faces]).reshape(-1, 2))
    gain = float((ours * truth).sum() / max((ours * ours).sum(), 1e-9))
    return float(np.abs(gain * ours - truth).mean())


def placement_error(ef, true_vertices: np.ndarray, top) -> tuple[float, float, float]:
    """(median, 90th percentile over the ear's vertices, mean over its 14 points) mm of an EarFit's
    adapted positions against the true vertices' projections."""
    m = ef.image_map
    sv = np.linalg.svd(m.jacobian(), compute_uv=False)
    px_per_mm = float(np.sqrt(sv[0] * sv[1]))
    d = np.linalg.norm(ef.adapted - m(true_vertices[top.vertices]), axis=1) / px_per_mm
    pts = np.array(list(top.points.values()))
    return float(np.median(d)), float(np.percentile(d, 90)), float(d[pts].mean())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True)
    ap.add_argument("--fits", required=True)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    from facefit.config import load_config, section
    from facefit.generic import load_generic_head
    from facefit.io import read_mesh, read_scan
    from facefit.io.images import read_image_rgb
    from facefit.register.fit import FitResult, fit_scan
    from facefit.texture.ears import ear_textures, ear_topology, fit_ear_in_image

    cfg = section(load_config(), "texture.ears")
    r = dataclasses.replace
    colour_variants = {"auto": cfg, "scan": r(cfg, min_seen_fraction=0.0, min_view_cos=0.0, fallback="skin"),
                       "skin": r(cfg, min_seen_fraction=1.0, min_view_cos=1.0, fallback="skin"),
                       "skin, cheek tone": r(cfg, min_seen_fraction=1.0, min_view_cos=1.0, fallback="skin", tone_min_pixels=10 ** 9),
                       "skin, AO 0.6": r(cfg, min_seen_fraction=1.0, min_view_cos=1.0, fallback="skin", ao_strength=0.6)}
    place_variants = {"fit's own ear (default)": r(cfg, reference_mesh="fit", local_adaptation="interpolate"),
                      "generic + interpolate": r(cfg, reference_mesh="generic", local_adaptation="interpolate"),
                      "generic + Eq. 18 as printed": r(cfg, reference_mesh="generic", local_adaptation="paper"),
                      "generic, global only": r(cfg, reference_mesh="generic", local_adaptation="none")}
    head = load_generic_head()
    db = Path(args.db)
    times, colour, place, modes = [], {k: [] for k in colour_variants}, {k: [] for k in place_variants}, []
    for scan_dir in sorted((db / "scans").iterdir()):
        sid = scan_dir.name
        scan, _ = read_scan(scan_dir / "scan.obj")
        fdir = Path(args.fits) / sid
        if not (fdir / "fit.npz").is_file():
            fit_scan(scan, None, load_config()).save(fdir)
        fit = FitResult.load(fdir)
        albedo = read_image_rgb(db / "truth" / sid / "albedo.png")
        truth = read_mesh(db / "truth" / sid / "head.ply").vertices
        ear_textures(fit, scan, scan.texture, cfg)  # warm the caches (generic head, ear topology)
        t = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            ear_textures(fit, scan, scan.texture, cfg)
            t.append((time.perf_counter() - t0) / 2)
        times.append(float(np.median(t)))
        for name, c in colour_variants.items():
            for ear in ear_textures(fit, scan, scan.texture, c):
                colour[name].append(ear_colour_error(ear, head, albedo))
                if name == "auto":
                    modes.append(f"{sid}/{ear.side}: {ear.report['mode']} (seen {ear.report.get('seen_fraction', 0):.2f}, "
                                 f"cos {ear.report.get('view_cos', 0):.2f})")
        for side in ("l", "r"):
            for name, c in place_variants.items():
                ef, _ = fit_ear_in_image(fit, scan, scan.texture.shape, side, c)
                if ef is not None and ef.view_cos >= cfg.min_view_cos:
                    place[name].append(placement_error(ef, truth, ear_topology(side)))
    print(f"{db}: {len(times)} scans")
    print(f"time per ear (both ears / 2, median of {args.repeats}): median {np.median(times) * 1000:.1f} ms, "
          f"max {max(times) * 1000:.1f} ms")
    print("modes: " + "; ".join(modes))
    print("placement against the true ear, mm (ears the image sees at cos >= min_view_cos):")
    for name, rows in place.items():
        if rows:
            a = np.array(rows)
            print(f"  {name:34s} vertices median {np.mean(a[:, 0]):.2f}, 90% {np.mean(a[:, 1]):.2f}; "
                  f"14 points {np.mean(a[:, 2]):.2f}  ({len(rows)} ears)")
    print("colour against the true albedo (mean |RGB| after gain, 0-255):")
    for name, e in colour.items():
        print(f"  {name:16s} mean {np.mean(e):.1f}, median {np.median(e):.1f}, max {np.max(e):.1f} ({len(e)} ears)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
