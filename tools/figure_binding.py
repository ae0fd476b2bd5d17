#!/usr/bin/env python
"""Figure: which vertices of james's automatic fit bind, seen from the front and the side, next to the
scan: bound (green), unbound as hair or clothing by the colour test (purple), unbound otherwise (red),
outside the visible face's definition left as they are; and how far the hair test moves the
vertices it unbinds (printed).

    python tools/figure_binding.py --james ../shared/real-scans/james --out docs/figures/binding_james.png
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def fit_colours(res, hair_off) -> np.ndarray:
    """(n, 3) vertex colours: green bound, purple bound without the hair test but not with it, red unbound."""
    col = np.tile([0.85, 0.25, 0.2], (len(res.bound), 1))
    col[res.bound] = (0.3, 0.72, 0.3)
    col[~res.bound & hair_off.bound] = (0.6, 0.3, 0.8)
    return col


def main(argv=None) -> int:
    from facefit.config import load_config
    from facefit.io import read_scan
    from facefit.mesh import Mesh
    from facefit.register.fit import fit_scan
    from facefit.render import montage, render, save_png

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--james", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    a = ap.parse_args(argv)
    scan, _ = read_scan(a.james / "james.obj", units="mm")
    cfg = load_config()
    cfg["register"]["local"]["hair_from_colour"] = True
    res = fit_scan(scan, cfg=cfg)
    off_cfg = load_config()
    off_cfg["register"]["local"]["hair_from_colour"] = False
    off = fit_scan(scan, cfg=off_cfg)
    R = res.scan_from_head[:3, :3] / np.cbrt(np.linalg.det(res.scan_from_head[:3, :3]))
    front, side, up = R @ [0, 0, 1.0], R @ [1.0, 0, 0], R @ [0, 1.0, 0]
    col = fit_colours(res, off)
    fc = col[res.faces].mean(1)
    fit = Mesh(res.vertices, res.faces)
    c = res.vertices.mean(0)
    ext = 300.0
    kw = dict(center=c, extent=ext, up=up, size=(420, 420))
    imgs = [render(fit, view=front, face_colors=fc, mode="color", **kw), render(scan, view=front, **kw),
            render(fit, view=side, face_colors=fc, mode="color", **kw), render(scan, view=side, **kw)]
    titles = ["fit: bound green, hair/clothing purple, other red", "scan (front)", "fit (side)", "scan (side)"]
    save_png(a.out, montage(imgs, columns=4, titles=titles))
    hair = ~res.bound & off.bound
    moved = np.linalg.norm(res.vertices - off.vertices, axis=1)[hair]
    # signed along the fit's outward normals: negative = the skull now lies inside the hair
    from facefit.mesh import vertex_normals
    signed = ((res.vertices - off.vertices) * vertex_normals(off.vertices, off.faces)).sum(1)[hair]
    print(f"hair/clothing vertices {hair.sum()}: moved median {np.median(moved):.2f} mm, 90th percentile "
          f"{np.percentile(moved, 90):.2f}, along the normal median {np.median(signed):+.2f} mm")
    print(f"bound {res.bound.sum()} (hair test off {off.bound.sum()}); visible face "
          f"{res.report['visible_face_bound_fraction']:.3f} (off {off.report['visible_face_bound_fraction']:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
