"""Pictures of simulated scans: the whole upright head, front and three-quarter (the pose undone with the truth pose).

    python -m facefit.synth.figures DB OUT_DIR [--ids s0000 s0001 ...]

writes OUT_DIR/scans_color.png and OUT_DIR/scans_shaded.png (one row per view, one column per scan).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import FacefitError

VIEWS = ("front", "three_quarter")  # front, and three-quarter from the subject's left


def upright_scan(db: str | Path, sid: str):
    """(scan Mesh in the subject frame (mm), landmarks {name: (3,)} in the subject frame) of scan `sid`."""
    from ..io import read_scan
    from ..mesh import Mesh, apply_transform
    from ..pipeline.layout import DatabaseLayout

    layout = DatabaseLayout(db)
    pose_path = layout.truth_dir(sid) / "pose.json"
    if not pose_path.is_file():
        raise FacefitError(f"{pose_path} is missing: give a database made by facefit make-db")
    T = np.array(json.loads(pose_path.read_text())["scan_from_subject"])
    m, _ = read_scan(layout.scan_dir(sid) / "scan.obj")
    inv = np.linalg.inv(T)
    lm = json.loads((layout.truth_dir(sid) / "landmarks.json").read_text())["landmarks"]
    lm = {k: apply_transform(inv, np.array([v]))[0] for k, v in lm.items()}
    return Mesh(apply_transform(inv, m.vertices), m.faces, uv=m.uv, texture=m.texture), lm


def head_frame(vertices: np.ndarray, margin: float = 1.06) -> tuple[np.ndarray, float]:
    """(centre (3,), extent mm) framing a whole upright scanned head (cap, ears, neck) from its vertices (n, 3).

    The 0.5 / 99.5 percentiles of the vertices bound the head, so a few stray samples do not shrink
    the picture; extent is the taller of the height and the width, times margin.
    """
    v = np.asarray(vertices, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise FacefitError(f"need (n, 3) scan vertices to frame a head, got {v.shape}: check the scan file")
    lo, hi = np.percentile(v, 0.5, axis=0), np.percentile(v, 99.5, axis=0)
    return (lo + hi) / 2, margin * float(max(hi[1] - lo[1], hi[0] - lo[0], hi[2] - lo[2]))


def head_views(mesh, mode: str, size: tuple[int, int] = (300, 360), extent: float | None = None) -> list[np.ndarray]:
    """(h, w, 3) uint8 renders (size = (w, h)) of an upright scan Mesh, one per VIEWS entry, the whole head in view.

    extent: the picture's height in mm (default: framed on the scan's own vertices, see head_frame).
    """
    from ..render import render

    c, ext = head_frame(mesh.vertices)
    ext = float(extent or ext)
    w, h = size
    # render's extent spans the image's shorter side (the width of a portrait picture)
    return [render(mesh, v, size=(w, h), center=c, extent=ext * min(w, h) / h, mode=mode, smooth=(mode == "shaded"))
            for v in VIEWS]


def scan_views(db: str | Path, sid: str, mode: str, size: tuple[int, int] = (300, 360),
               extent: float | None = None) -> list[np.ndarray]:
    """head_views of scan `sid` of a database, upright."""
    return head_views(upright_scan(db, sid)[0], mode, size, extent)


def scan_figure(db: str | Path, ids: list[str], modes: tuple[str, ...] = ("color", "shaded")) -> dict[str, np.ndarray]:
    """{mode: montage}: columns are scans, rows are the front and three-quarter views, one shared scale."""
    meshes = [upright_scan(db, sid)[0] for sid in ids]
    ext = max(head_frame(m.vertices)[1] for m in meshes)  # the same mm per pixel everywhere: sizes compare
    out = {}
    for mode in modes:
        # a white gutter between the pictures, so wide shoulders do not run into the next head
        cols = [[np.pad(img, ((0, 0), (6, 6), (0, 0)), constant_values=255) for img in head_views(m, mode, extent=ext)]
                for m in meshes]
        out[mode] = np.concatenate([np.concatenate([c[k] for c in cols], 1) for k in range(len(VIEWS))], 0)
    return out


def main(argv=None) -> int:
    import argparse

    from ..render import save_png

    p = argparse.ArgumentParser(description="upright front / three-quarter pictures of simulated scans")
    p.add_argument("db")
    p.add_argument("out_dir")
    p.add_argument("--ids", nargs="*", default=None)
    a = p.parse_args(argv)
    from ..pipeline.layout import DatabaseLayout

    ids = a.ids or sorted(d.name for d in DatabaseLayout(a.db).scans.iterdir())[:6]
    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figs = scan_figure(a.db, ids)
    save_png(out / "scans_color.png", figs["color"])
    save_png(out / "scans_shaded.png", figs["shaded"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
