"""Pictures of simulated scans: upright front and three-quarter views (the pose undone with the truth pose).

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

    db = Path(db)
    pose_path = db / "truth" / sid / "pose.json"
    if not pose_path.is_file():
        raise FacefitError(f"{pose_path} is missing: give a database made by facefit make-db")
    T = np.array(json.loads(pose_path.read_text())["scan_from_subject"])
    m, _ = read_scan(db / "scans" / sid / "scan.obj")
    inv = np.linalg.inv(T)
    lm = json.loads((db / "truth" / sid / "landmarks.json").read_text())["landmarks"]
    lm = {k: apply_transform(inv, np.array([v]))[0] for k, v in lm.items()}
    return Mesh(apply_transform(inv, m.vertices), m.faces, uv=m.uv, texture=m.texture), lm


def scan_views(db: str | Path, sid: str, mode: str, size: int = 360, extent: float = 190.0) -> list[np.ndarray]:
    """(size, size, 3) uint8 renders of scan `sid`, upright, one per VIEWS entry, centred near the nose."""
    from ..render import render

    m, lm = upright_scan(db, sid)
    c = lm.get("prn", m.vertices.mean(0)) - np.array([0.0, 10.0, 25.0])
    return [render(m, v, size=(size, size), center=c, extent=extent, mode=mode, smooth=(mode == "shaded"))
            for v in VIEWS]


def scan_figure(db: str | Path, ids: list[str], mode: str) -> np.ndarray:
    """A montage: columns are scans, rows are the front and three-quarter views."""
    cols = [scan_views(db, sid, mode) for sid in ids]
    rows = [np.concatenate([c[k] for c in cols], 1) for k in range(len(VIEWS))]
    return np.concatenate(rows, 0)


def main(argv=None) -> int:
    import argparse

    from ..render import save_png

    p = argparse.ArgumentParser(description="upright front / three-quarter pictures of simulated scans")
    p.add_argument("db")
    p.add_argument("out_dir")
    p.add_argument("--ids", nargs="*", default=None)
    a = p.parse_args(argv)
    ids = a.ids or sorted(d.name for d in (Path(a.db) / "scans").iterdir())[:4]
    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_png(out / "scans_color.png", scan_figure(a.db, ids, "color"))
    save_png(out / "scans_shaded.png", scan_figure(a.db, ids, "shaded"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
