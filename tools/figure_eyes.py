#!/usr/bin/env python3
"""The eyes of a textured fit, seen from the front, without and with the eyes' own textures
(facefit.texture.eyes), beside the scan; and how near each comes to the scan in the eye openings.

    python tools/figure_eyes.py --fit FIT --scan SCAN --out docs/figures/texture_eyes.png

Per eye: the scan (its colour image on its mesh), the fit textured with the cylinder alone
([texture] eye_chart = false) and with the eye textures (the shipped configuration), orthographic
front views of the head frame centred between the eye's corners. Printed: PSNR (dB, colours 0..1)
of each textured render against the scan's render over the pixels where the fit shows its eye
sockets (the openings), and the mean colour distance there (0..255).
"""
from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


SIZE = 300
EXTENT_MM = 40.0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fit", required=True)
    p.add_argument("--scan", required=True)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)

    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.io import read_scan
    from facefit.register.fit import FitResult
    from facefit.render import montage, render, save_png
    from facefit.texture.figures import face_pixels, materials_layout, psnr_over
    from facefit.texture.fill import socket_faces
    from facefit.texture.head import texture_fit
    from facefit.texture.morph import render_textured

    head = load_generic_head()
    fit = FitResult.load(args.fit)
    scan, info = read_scan(args.scan, units=(fit.report.get("scan") or {}).get("units", "auto"))
    cfg = load_config()
    variants = {}
    for name, on in (("cylinder only", False), ("eye textures", True)):
        c = copy.deepcopy(cfg)
        c["texture"]["eye_chart"] = on
        r = texture_fit(fit, scan, scan.texture, c, corner_uv=info.get("corner_uv"))
        variants[name] = materials_layout(r.materials)
    T = head.head_frame(fit.vertices)
    R = T[:3, :3]
    lm = head.points("landmarks")
    tiles, titles = [], []
    for side in ("r", "l"):
        c = 0.5 * (fit.vertices[lm[f"en_{side}"]] + fit.vertices[lm[f"ex_{side}"]])
        view = dict(view=R[2], up=R[1], center=c, extent=EXTENT_MM, size=(SIZE, SIZE))
        ref = render(scan, mode="color", smooth=True, **view)
        mask = face_pixels(fit.vertices, fit.faces, socket_faces(head), **view)
        tiles.append(ref)
        titles.append(f"scan, eye {side}")
        for name, (lay, imgs) in variants.items():
            img = render_textured(fit.vertices, fit.faces, lay, imgs, R[2], SIZE, c, EXTENT_MM, up=R[1])
            psnr, dist = psnr_over(img, ref, mask)
            print(f"eye {side}, {name}: PSNR {psnr:.2f} dB, mean colour distance {dist:.1f} over {int(mask.sum())} "
                  "opening pixels")
            tiles.append(img)
            titles.append(f"{name}: {psnr:.1f} dB")
    save_png(args.out, montage(tiles, columns=3, titles=titles))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
