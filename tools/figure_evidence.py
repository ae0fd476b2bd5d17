#!/usr/bin/env python
"""Figure: the real scan (james) seen from the front of its automatic fit, with its markup points matched
to Farkas names (blue), the fit without the colour evidence (yellow) and with it (red), for the crisp
landmarks.

    python tools/figure_evidence.py --james ../shared/real-scans/james --out docs/figures/evidence_james.png
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / "tools"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

NAMES = ("en_l", "en_r", "ex_l", "ex_r", "prn", "sn", "ch_l", "ch_r", "ls", "li")


def main(argv=None) -> int:
    import bench_ood
    import cv2

    from facefit.config import load_config
    from facefit.io import read_scan
    from facefit.mesh import apply_transform
    from facefit.register.evidence import frontal_image
    from facefit.register.fit import fit_scan
    from facefit.render import montage, save_png

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--james", type=Path, required=True)
    p.add_argument("--out", type=Path, default=REPO / "docs" / "figures" / "evidence_james.png")
    args = p.parse_args(argv)
    scan, _ = read_scan(args.james / "james.obj", units="mm")
    pts = np.asarray(json.loads((args.james / "james.ljson").read_text())["groups"]["LJSON"]["landmarks"]["points"])
    mark, _ = bench_ood.markup_landmarks(pts)
    cfg = load_config()
    off = load_config()
    off["register"]["evidence"]["enabled"] = False
    with_ev, without = fit_scan(scan, cfg=cfg), fit_scan(scan, cfg=off)
    Hs = np.linalg.inv(with_ev.scan_from_head)
    V = apply_transform(Hs, scan.vertices)
    head = {n: apply_transform(Hs, np.asarray(p)[None])[0] for n, p in with_ev.landmarks.items()}
    centre = (head["en_l"] + head["en_r"] + head["ch_l"] + head["ch_r"]) / 4 + np.array([0.0, 3.0, 0.0])
    img = frontal_image(V, scan.faces, scan.uv, scan.texture, centre, 50.0, 52.0, 0.2)
    tiles, titles = [], []
    for title, sets in (("markup (blue), fit without colour evidence (yellow)", [(mark, (40, 90, 255)), (without.landmarks, (255, 220, 0))]),
                        ("markup (blue), fit with colour evidence (red)", [(mark, (40, 90, 255)), (with_ev.landmarks, (255, 40, 40))])):
        im = np.ascontiguousarray((img.rgb * 255).astype(np.uint8))
        for points, colour in sets:
            for n in NAMES:
                r, c = img.pixel(apply_transform(Hs, np.asarray(points[n])[None]))[0]
                cv2.circle(im, (int(round(c)), int(round(r))), 4, colour, -1)
        tiles.append(im)
        titles.append(title)
    save_png(args.out, montage(tiles, columns=2, titles=titles))
    err = {k: np.mean([np.linalg.norm(np.asarray(f.landmarks[n]) - mark[n]) for n in NAMES]) for k, f in
           (("without", without), ("with", with_ev))}
    print(f"wrote {args.out}; crisp-10 from the markup: without {err['without']:.2f} mm, with {err['with']:.2f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
