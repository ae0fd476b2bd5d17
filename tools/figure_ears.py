#!/usr/bin/env python3
"""Pictures for docs/ears_and_morph.md: the paper's ear-fitting figure redone with the toolkit's renders.

    python tools/figure_ears.py --fit FIT --scan SCAN --side l --out docs/figures/ears_fit_cylindrical.png
    python tools/figure_ears.py --fit FIT --scan SCAN --compare CFG_KEY=VALUE ... --out PNG

Panels: (a) the reference ear (the generic head's ear, shaded, its 14 points); (b) the subject's ear in
the scan's colour image with its 14 target points (green) and the reference ear after the global
alignment (Eq. 16-17; its points red); (c) after the local adaptation (Eq. 18-19); (d) the fit rendered
with the ear texture (ear close-up) and (e) the whole head from that side."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

TILE = 300


def _tile(img: np.ndarray) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    k = TILE / max(h, w)
    img = cv2.resize(img, (max(1, int(w * k)), max(1, int(h * k))), interpolation=cv2.INTER_CUBIC)
    out = np.full((TILE, TILE, 3), 255, np.uint8)
    y, x = (TILE - img.shape[0]) // 2, (TILE - img.shape[1]) // 2
    out[y:y + img.shape[0], x:x + img.shape[1]] = img
    return out


def _overlay(image, lo, k, tri_px, points_red=None, points_green=None):
    """The crop image enlarged k times with a wireframe (triangles (t, 3, 2) px) and points."""
    import cv2

    big = cv2.resize(image, None, fx=k, fy=k, interpolation=cv2.INTER_CUBIC)
    bgr = np.ascontiguousarray(big[..., ::-1])
    wire = bgr.copy()
    for tri in tri_px:
        p = np.round((tri - lo + 0.5) * k * 16).astype(np.int32)
        cv2.polylines(wire, [p], True, (255, 255, 255), 1, cv2.LINE_AA, shift=4)
    bgr = cv2.addWeighted(bgr, 0.65, wire, 0.35, 0.0)  # a faint wireframe: the image stays readable
    for pts, col in ((points_green, (40, 200, 40)), (points_red, (40, 40, 230))):
        for p in (pts or {}).values():
            q = tuple(int(v) for v in np.round((np.asarray(p) - lo + 0.5) * k))
            cv2.circle(bgr, q, 4, col, -1, cv2.LINE_AA)
    return bgr[..., ::-1].copy()


def ear_figure(fit, scan, side: str, cfg) -> list[np.ndarray]:
    from facefit.generic import load_generic_head
    from facefit.render import render
    from facefit.texture.ears import ear_textures, ear_topology, fit_ear_in_image
    from facefit.texture.morph import fit_textured, render_textured

    head = load_generic_head()
    top = ear_topology(side)
    lat = np.array([1.0 if side == "l" else -1.0, 0, 0])
    lo3, hi3 = head.ear_box(side)
    c3 = 0.5 * (lo3 + hi3)
    pts3 = {n: head.vertices[top.vertices[i]] for n, i in top.points.items()}
    a = render(head.mesh, lat, size=(TILE, TILE), points=pts3, center=c3, extent=1.3 * float(np.ptp(head.vertices[top.vertices][:, 1])))
    ef, rep = fit_ear_in_image(fit, scan, scan.texture.shape, side, cfg)
    tiles = [a]
    if ef is not None:
        allp = np.concatenate([ef.aligned, ef.adapted])
        lo = np.floor(allp.min(0) - 6).astype(int)
        hi = np.ceil(allp.max(0) + 6).astype(int)
        lo, hi = np.maximum(lo, 0), np.minimum(hi, [scan.texture.shape[1] - 1, scan.texture.shape[0] - 1])
        crop = scan.texture[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
        k = max(1, int(TILE / max(crop.shape[:2])))
        tri = top.local_faces
        al = {n: ef.aligned[i] for n, i in top.points.items()}
        ad = {n: ef.adapted[i] for n, i in top.points.items()}
        tiles.append(_tile(_overlay(crop, lo, k, ef.aligned[tri], al, ef.target_points)))
        tiles.append(_tile(_overlay(crop, lo, k, ef.adapted[tri], ad, ef.target_points)))
    else:
        tiles += [np.full((TILE, TILE, 3), 255, np.uint8)] * 2
    ears = ear_textures(fit, scan, scan.texture, cfg)
    layout, images = fit_textured(fit, scan.texture, ears)
    R = fit.scan_from_head[:3, :3] / np.cbrt(np.linalg.det(fit.scan_from_head[:3, :3]))
    V = fit.vertices @ R  # into the generic head's orientation, for the named views
    ev = V[top.vertices]
    ext = 1.4 * float(np.ptp(ev[:, 1]))
    tiles.append(render_textured(V, fit.faces, layout, images, lat + [0, 0, 0.15], TILE, ev.mean(0), ext))
    tiles.append(render_textured(V, fit.faces, layout, images, lat + [0, 0, 0.6], TILE, V.mean(0),
                                 1.1 * float(np.linalg.norm(np.ptp(V, 0))) / np.sqrt(2)))
    erep = {e.side: e.report for e in ears}[side]
    return tiles, erep["mode"], erep


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", required=True, action="append", help="fit folder (repeat for more rows)")
    ap.add_argument("--scan", required=True, action="append", help="its scan (repeat, same order)")
    ap.add_argument("--side", action="append", help="ear side per row (default l)")
    ap.add_argument("--title", action="append", help="row titles")
    ap.add_argument("--reference", choices=["generic", "fit"], default="generic",
                    help="the reference ear warped in the picture (default generic: the paper's; [texture.ears] default is fit)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    import dataclasses

    from facefit.config import load_config, section
    from facefit.io import read_scan
    from facefit.register.fit import FitResult
    from facefit.render import montage, save_png

    cfg = dataclasses.replace(section(load_config(), "texture.ears"), reference_mesh=args.reference)
    sides = args.side or ["l"] * len(args.fit)
    rows, titles = [], []
    for i, (f, s) in enumerate(zip(args.fit, args.scan)):
        scan, _ = read_scan(s)
        tiles, mode, rep = ear_figure(FitResult.load(f), scan, sides[i], cfg)
        name = args.title[i] if args.title else Path(s).stem
        rows += tiles
        titles += [f"{name}: reference ear", "global alignment", "local adaptation",
                   f"textured ({mode})", "head"]
        print(f"{name} ear {sides[i]}: mode {mode}, seen {rep.get('seen_fraction', 0):.2f}, "
              f"view cos {rep.get('view_cos')}, point error global {rep.get('point_error_px', {}).get('global')} px",
              file=sys.stderr)
    save_png(args.out, montage(rows, 5, titles))
    return 0


if __name__ == "__main__":
    sys.exit(main())
