#!/usr/bin/env python
"""The fold-overs that the last step of `facefit fit` unfolds, before and after: a picture.

    python tools/figure_unfold.py --db DB --scan s0007 [--out docs/figures/unfold.png]

Fits the scan automatically twice, without the unfolding (`[register.unfold] max_passes = 0`) and with it,
and renders both in the head frame, triangles flipped against the generic head (after its best
similarity onto the fit) in red: the whole head from the side, the ear and the eye close up.
"""
from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(REPO))

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    from bench_register import fold_over_faces
    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.io import read_scan
    from facefit.mesh import Mesh
    from facefit.register.fit import fit_scan
    from facefit.render import montage, render, save_png

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--db", type=Path, required=True, help="a make-db database")
    p.add_argument("--scan", default="s0000", help="scan id in DB/scans")
    p.add_argument("--out", type=Path, default=Path("docs/figures/unfold.png"))
    p.add_argument("--size", type=int, default=360)
    a = p.parse_args(argv)

    head = load_generic_head()
    scan, _ = read_scan(a.db / "scans" / a.scan / "scan.obj", units="mm")
    lm = head.points("landmarks")
    tiles, titles = [], []
    for label, passes in (("without unfolding", 0), ("with unfolding", None)):
        cfg = copy.deepcopy(load_config())
        if passes is not None:
            cfg["register"]["unfold"]["max_passes"] = passes
        r = fit_scan(scan, None, cfg=cfg, head=head)
        folded = fold_over_faces(r.vertices, head.vertices, head.faces)
        fit = Mesh(r.head_frame_vertices, head.faces)  # the fit turned into the generic head's frame
        colors = np.tile([0.8, 0.78, 0.76], (len(head.faces), 1))
        colors[folded] = [0.9, 0.1, 0.1]
        V = fit.vertices
        ear = V[lm["t_r"]]
        eye = 0.5 * (V[lm["en_r"]] + V[lm["ex_r"]])
        for view, center, extent, what in (("right", None, None, "head"), ("right", ear, 45.0, "right ear"),
                                           ("front", eye, 30.0, "right eye")):
            tiles.append(render(fit, view, (a.size, a.size), center=center, extent=extent, face_colors=colors))
            titles.append(f"{label}: {what}" + (f", {int(folded.sum())} folded" if what == "head" else ""))
        print(f"{a.scan} {label}: {int(folded.sum())} triangles folded against the generic head", file=sys.stderr)
    save_png(a.out, montage(tiles, columns=3, titles=titles))
    print(f"wrote {a.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
