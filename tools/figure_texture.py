#!/usr/bin/env python3
"""Pictures for docs/texture.md: the paper's Fig. 9, 10 and 13 redone with the toolkit's own renders.

    python tools/figure_texture.py --fit FIT --scan SCAN --out docs/figures/texture_NAME [--compare-paper]

Writes NAME_fig9.png (a: the texture from the scan after cap and hair removal, the rest white;
b: the texture mesh's triangles coloured by binding: red all corners bound, blue some, green none),
NAME_fig10.png (the full-head cylindrical texture), NAME_fig13.png (the textured head from four
sides, ears with their own texture), and with --compare-paper NAME_border.png (a crop across the
seen/filled border: the paper's Eq. 14-15 alone beside facefit's detail and gradient-domain blend).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def triangle_cases_image(face_uv: np.ndarray, face_case: np.ndarray, texel_face: np.ndarray, width: int,
                         height: int) -> np.ndarray:
    """(height, width, 3) uint8: each texel coloured by the case of the face it shows (red: all corners
    bound, blue: some, green: none; white: no face), the edges of the faces that show drawn dark."""
    import cv2

    colours = np.array([[255, 255, 255], [220, 60, 50], [60, 90, 220], [60, 170, 80]], np.uint8)
    case = np.where(texel_face >= 0, face_case[np.maximum(texel_face, 0)], 0)
    img = colours[case].reshape(height, width, 3).copy()
    shown = np.unique(texel_face[texel_face >= 0])
    for shift in (0.0, -1.0):
        pts = face_uv[shown].copy()
        pts[..., 0] += shift
        px = np.round(np.stack([pts[..., 0] * width, (1.0 - pts[..., 1]) * height], -1) * 4).astype(np.int32)
        cv2.polylines(img, list(px), True, (40, 40, 40), 1, lineType=cv2.LINE_AA, shift=2)
    return img


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fit", type=Path, required=True)
    p.add_argument("--scan", type=Path, required=True)
    p.add_argument("--out", required=True, help="prefix of the PNGs (e.g. docs/figures/texture_cyl)")
    p.add_argument("--compare-paper", action="store_true")
    args = p.parse_args(argv)

    import cv2

    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.io import read_scan
    from facefit.register.fit import FitResult
    from facefit.render import montage, save_png
    from facefit.texture.figures import render_views
    from facefit.texture.fill import ScanLookup, fill_texture
    from facefit.texture.head import bind_fit, texture_config, texture_fit

    cfg = load_config()
    tc = texture_config(cfg)
    fit = FitResult.load(args.fit)
    scan, info = read_scan(args.scan, units=(fit.report.get("scan") or {}).get("units", "auto"))
    corner = info.get("corner_uv")
    result = texture_fit(fit, scan, scan.texture, cfg, corner_uv=corner)
    tex = result.texture
    H, W = tex.image.shape[:2]

    # Fig. 9 (a) the scan's texels after cap and hair removal; (b) triangles by binding case
    a = np.where(tex.seen[..., None], tex.image, 255).astype(np.uint8)
    from facefit.texture.fill import texture_layout

    b = triangle_cases_image(tex.face_uv, tex.face_case, texture_layout(tc).texel_face, W, H)
    save_png(f"{args.out}_fig9.png", montage([a, b], columns=1,
                                             titles=["(a) from the scan, cap and hair removed",
                                                     "(b) red: all corners bound, blue: some, green: none"]))
    # Fig. 10 the full-head texture
    save_png(f"{args.out}_fig10.png", tex.image)
    # Fig. 13 the textured head from four sides
    head = load_generic_head()
    T = head.head_frame(fit.vertices)
    views = render_views(fit.vertices, fit.faces, result.materials, views=("front", "three_quarter", "left", "back"),
                         size=(300, 360), frame=T)
    save_png(f"{args.out}_fig13.png", montage(views, titles=["front", "three quarter", "left", "back"]))
    if args.compare_paper:
        lookup = ScanLookup.build(scan, scan.texture, corner)
        paper_cfg = replace(tc, detail=False, blend=False)
        binding = bind_fit(fit, lookup, scan.texture, paper_cfg)
        paper = fill_texture(fit.vertices, fit.faces, binding, lookup, paper_cfg)
        # the crop: where the seen skin meets removed cap or hair, nearest the middle of the face
        from facefit.texture.fill import _dilate_wrap

        border = tex.seen & _dilate_wrap(tex.removed, 2)
        rows, cols = np.nonzero(border[: H // 2])
        if len(rows):
            r0 = int(np.median(rows))
            c0 = int(cols[np.argmin(np.abs(cols - W // 2))])
        else:
            r0, c0 = H // 3, W // 2
        r0, c0 = min(max(r0 - 60, 0), H - 120), min(max(c0 - 100, 0), W - 200)
        crops = [cv2.resize(im[r0:r0 + 120, c0:c0 + 200], (400, 240), interpolation=cv2.INTER_NEAREST)
                 for im in (paper.image, tex.image)]
        save_png(f"{args.out}_border.png", montage(crops, titles=["paper: Eq. 14-15", "facefit: detail + blend"]))
    print(f"figure_texture: {args.out}_fig9.png, _fig10.png, _fig13.png" + (", _border.png" if args.compare_paper else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
