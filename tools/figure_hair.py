#!/usr/bin/env python
"""A cut through a simulated head with hair volume: the scan, the truth skull and fits, side by side.

    python tools/figure_hair.py --db WORK/db_hair --scan s0000 --out docs/figures/hair_cut.png \\
        [--config-b hair_off.toml --label-b "hair not found"]
    python tools/figure_hair.py --scan-file ../shared/real-scans/james/james.obj --out james_cut.png ...

Fits the scan with the default configuration ("hair found") and, with --config-b, with that overlay (e.g.
[register.hair] enabled = false), then draws the midsagittal and a coronal cut (3 mm behind the ears'
midpoint ... the plane through the tragions) in the subject's frame (y up, z forward): scan points within
0.8 mm of the plane grey, the truth head (the skull under the hair) green, the fits red and blue.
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


def section_segments(vertices: np.ndarray, faces: np.ndarray, axis: int, value: float) -> np.ndarray:
    """(k, 2, 3) segments where the triangle mesh (vertices (n, 3), faces (m, 3)) crosses the plane
    coordinate[axis] = value."""
    d = vertices[:, axis] - value
    D = d[faces]
    s = np.sign(D)
    cross = (s.max(1) > 0) & (s.min(1) < 0)
    out = []
    for f in faces[cross]:
        pts = []
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            if (d[a] > 0) != (d[b] > 0):
                t = d[a] / (d[a] - d[b])
                pts.append(vertices[a] + t * (vertices[b] - vertices[a]))
        if len(pts) == 2:
            out.append(pts)
    return np.asarray(out).reshape(-1, 2, 3)


def draw_cut(scan_v: np.ndarray, scan_f: np.ndarray, meshes: list[tuple[np.ndarray, np.ndarray, tuple]], axis: int,
             value: float, u: int, v: int, size: int = 640, title: str = "") -> np.ndarray:
    """(size, size, 3) uint8 BGR: the scan's section (vertices (n, 3), faces (m, 3)) as grey dots and the
    meshes' sections [(vertices, faces, BGR colour)] as lines, plotted on coordinates u (right) and v (up)."""
    import cv2

    scan_seg = section_segments(scan_v, scan_f, axis, value)
    t = np.linspace(0.0, 1.0, 4)[None, :, None]
    near = (scan_seg[:, :1] * (1 - t) + scan_seg[:, 1:] * t).reshape(-1, 3)  # dots along the scan's section
    segs = [section_segments(V, F, axis, value) for V, F, _ in meshes]
    allp = np.concatenate([near[:, [u, v]]] + [s.reshape(-1, 3)[:, [u, v]] for s in segs if len(s)])
    lo, hi = allp.min(0) - 10, allp.max(0) + 10
    scale = (size - 40) / float((hi - lo).max())
    img = np.full((size, size, 3), 255, np.uint8)

    def px(p):
        return np.stack([20 + (p[:, 0] - lo[0]) * scale, size - 20 - (p[:, 1] - lo[1]) * scale], 1).round().astype(int)

    for q in px(near[:, [u, v]]):
        cv2.circle(img, tuple(int(x) for x in q), 1, (150, 150, 150), -1)
    for s, (_, _, col) in zip(segs, meshes):
        for a, b in zip(px(s[:, 0][:, [u, v]]), px(s[:, 1][:, [u, v]])):
            cv2.line(img, tuple(int(x) for x in a), tuple(int(x) for x in b), col, 2, cv2.LINE_AA)
    # a 20 mm scale bar
    cv2.line(img, (20, size - 10), (20 + int(20 * scale), size - 10), (0, 0, 0), 2)
    cv2.putText(img, "20 mm", (24 + int(20 * scale), size - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    if title:
        cv2.putText(img, title, (10, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def main(argv=None) -> int:
    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.io import read_mesh, read_scan
    from facefit.mesh import apply_transform
    from facefit.register.fit import fit_scan
    from facefit.render import montage, save_png

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", type=Path, help="a make-db database (with --scan), or:")
    ap.add_argument("--scan-file", type=Path, help="a real scan (no truth: the cut in the first fit's head frame)")
    ap.add_argument("--scan", default="s0000")
    ap.add_argument("--config-b", type=Path, help="a TOML overlay for the second fit")
    ap.add_argument("--label-a", default="hair found (default)")
    ap.add_argument("--label-b", default="hair not found")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    head = load_generic_head()
    real = a.scan_file is not None
    scan, _ = read_scan(a.scan_file if real else a.db / "scans" / a.scan / "scan.obj", units="mm")
    fits = [(fit_scan(scan, cfg=load_config()), a.label_a, (40, 40, 220))]
    if a.config_b:
        fits.append((fit_scan(scan, cfg=load_config(a.config_b)), a.label_b, (220, 90, 30)))
    if real:  # the first fit's head frame stands in for the subject's
        Ti = head.head_frame(fits[0][0].vertices)
        tv = None
    else:
        T = np.asarray(json.loads((a.db / "truth" / a.scan / "pose.json").read_text())["scan_from_subject"])
        Ti = np.linalg.inv(T)
        tv = apply_transform(Ti, read_mesh(a.db / "truth" / a.scan / "head.ply").vertices)
    sv = apply_transform(Ti, scan.vertices)
    lm = head.points("landmarks")
    ref = tv if tv is not None else apply_transform(Ti, fits[0][0].vertices)
    mid_x = float(ref[[lm["en_l"], lm["en_r"]], 0].mean())
    ear_z = float(ref[[lm["t_l"], lm["t_r"]], 2].mean())
    from facefit.mesh import Mesh
    from facefit.render import render

    subject_scan = Mesh(sv, scan.faces, uv=scan.uv, texture=scan.texture)
    views = [render(subject_scan, np.array([1.0, 0.1, 0.2]), size=(640, 640), mode="color"),
             render(subject_scan, np.array([0.3, 0.2, 1.0]), size=(640, 640), mode="color")]
    panels = []
    for k, (res, label, col) in enumerate(fits):
        fv = apply_transform(Ti, res.vertices)
        meshes = ([(tv, head.faces, (60, 160, 60))] if tv is not None else []) + [(fv, head.faces, col)]
        panels.append(views[k % 2])
        panels.append(draw_cut(sv, scan.faces, meshes, 0, mid_x, 2, 1, title=f"midline: {label}")[..., ::-1])
        panels.append(draw_cut(sv, scan.faces, meshes, 2, ear_z, 0, 1, title=f"through the ears: {label}")[..., ::-1])
    save_png(a.out, montage(panels, columns=3))
    print(f"figure_hair: {a.out} (grey scan points, green truth skull, red / blue the fits)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
