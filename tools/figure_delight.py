#!/usr/bin/env python3
"""Shading removal before and after, for docs/texture.md.

    python tools/figure_delight.py --fit FIT --scan SCAN --out docs/figures/texture_delight_NAME.png

One picture: the face of the cylindrical texture ([texture] delight = false, then true; the texels
as they are, no render light), the relative shading that was divided out (grey 128 = 1, +-25 %
over the range), then front and three-quarter renders of the textured head both ways. Prints the
lighting the texture step found (texture.json "lighting") and the texture step's seconds both ways.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fit", type=Path, required=True)
    p.add_argument("--scan", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True, help="the PNG")
    args = p.parse_args(argv)

    import cv2

    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.io import read_scan
    from facefit.register.fit import FitResult
    from facefit.render import montage, save_png
    from facefit.texture.export import head_materials
    from facefit.texture.figures import render_views
    from facefit.texture.fill import ScanLookup, fill_texture
    from facefit.texture.head import bind_fit, texture_config

    cfg = load_config()
    tc = texture_config(cfg)
    fit = FitResult.load(args.fit)
    scan, info = read_scan(args.scan, units=(fit.report.get("scan") or {}).get("units", "auto"))
    lookup = ScanLookup.build(scan, scan.texture, info.get("corner_uv"))
    textures, seconds = {}, {}
    for on in (False, True):
        c = replace(tc, delight=on)
        binding = bind_fit(fit, lookup, scan.texture, c)
        t0 = time.process_time()
        textures[on] = fill_texture(fit.vertices, fit.faces, binding, lookup, c)
        seconds[on] = time.process_time() - t0
    off, on = textures[False], textures[True]
    print(json.dumps(on.report["lighting"], indent=1))
    print(f"fill CPU seconds: delight off {seconds[False]:.3f}, on {seconds[True]:.3f} "
          f"(its own step {on.report['seconds'].get('delight', 0.0):.3f} s wall)")
    H, W = off.image.shape[:2]
    # the face: the seen texels' bounding box in the front half of the cylinder
    rows, cols = np.nonzero(on.seen[:, W // 4: 3 * W // 4])
    r0, r1 = max(int(np.percentile(rows, 1)) - 10, 0), min(int(np.percentile(rows, 99)) + 10, H)
    c0, c1 = max(int(np.percentile(cols, 1)) + W // 4 - 10, 0), min(int(np.percentile(cols, 99)) + W // 4 + 10, W)
    size = (300, 360)

    def crop(img: np.ndarray) -> np.ndarray:
        return cv2.resize(np.ascontiguousarray(img[r0:r1, c0:c1]), size, interpolation=cv2.INTER_AREA)

    a = off.image.astype(np.float64)
    b = np.maximum(on.image.astype(np.float64), 1.0)
    ratio = np.where(on.seen, a.mean(2) / b.mean(2), 1.0)
    shade = (np.clip(0.5 + (ratio - 1.0) / 0.5, 0.0, 1.0) * 255).astype(np.uint8)
    shade = np.where(on.covered, shade, 255)[..., None].repeat(3, 2)
    head = load_generic_head()
    T = head.head_frame(fit.vertices)
    renders = {}
    for key, tex in textures.items():
        mats = head_materials(len(fit.faces), tex.face_uv, tex.image, [])
        renders[key] = render_views(fit.vertices, fit.faces, mats, views=("front", "three_quarter"), size=size, frame=T)
    tiles = [crop(off.image), crop(on.image), crop(shade), np.full_like(renders[True][1], 255),
             renders[False][0], renders[True][0], renders[False][1], renders[True][1]]
    titles = ["texture, as scanned", "shading removed", "shading divided out (+-25 %)", "",
              "render, as scanned", "render, removed", "as scanned", "removed"]
    save_png(args.out, montage(tiles, columns=4, titles=titles))
    print(f"figure_delight: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
