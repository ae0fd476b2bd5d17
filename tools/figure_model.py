#!/usr/bin/env python3
"""Pictures of the shape model for docs/ (rendered with facefit/render.py):

    python tools/figure_model.py MODEL --out docs/figures [--start FIT]

- measurements_<feature>.png: the catalogue on the generic head, front and profile: landmarks,
  a line per shortest / axial / inclination / angle measurement, the tangential curves as dots;
- model_edit.png (with --start): the paper's Fig. 18, a person edited one measurement at a time:
  the start, then each edit (three-quarter view) above a map of how far each vertex moved (white 0,
  red HEAT_MM or more).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

EXTENT = 200.0  # mm across a tile
HEAT_MM = 5.0  # the displacement maps' full red
COLORS = {"shortest": (220, 40, 40), "axial": (30, 110, 220), "tangential": (20, 160, 60),
          "inclination": (200, 120, 0), "angle": (150, 40, 170)}


def _project(P, centre, extent, view, size):
    from facefit.render import look_at, view_direction

    d = view_direction(view) if isinstance(view, str) else np.asarray(view, float) / np.linalg.norm(view)
    R = look_at(centre + d, centre, (0.0, 1.0, 0.0))
    w, h = size
    scale = extent / min(w, h)
    rel = np.asarray(P) - centre
    return np.stack([(rel @ R[0]) / scale + w / 2 - 0.5, h / 2 - 0.5 - (rel @ R[1]) / scale], -1)


def measurement_pictures(model, out: Path) -> list[Path]:
    import cv2

    from facefit.generic import load_generic_head
    from facefit.render import montage, render, save_png

    head = load_generic_head()
    V = head.vertices
    from facefit.model.anthropometry import measured_points

    lm = {n: V[i] for n, i in measured_points(head).items()}
    measurer = model.measurer
    curve_of = {}
    k = 0
    for m in model.catalog:
        if m.type == "tangential":
            i, j, t = measurer.curves[k]
            curve_of[m.name] = V[i] * (1 - t)[:, None] + V[j] * t[:, None]
            k += 1
    paths = []
    size = (520, 520)
    features = list(dict.fromkeys(m.feature for m in model.catalog))
    for feature in features:
        ms = [m for m in model.catalog if m.feature == feature]
        names = sorted({n for m in ms for n in m.landmarks})
        if feature == "ears":  # the left ear, from its side and from behind it
            names = [n for n in names if n.startswith("ear_l")]
            ms = [m for m in ms if all(n.startswith("ear_l") for n in m.landmarks)]
            views = ("left", np.array([0.7, 0.1, -0.7]))
        else:
            views = ("front", "left")
        P = np.array([lm[n] for n in names])
        centre = P.mean(0)
        extent = float(np.clip(1.5 * np.ptp(P[:, :2], axis=0).max(), 70.0, 160.0))
        tiles = []
        for view in views:
            dots = {n: lm[n] for n in names}
            for name, C in curve_of.items():
                if name.startswith(feature + "."):
                    for q, p in enumerate(C[1:-1]):
                        dots[f"{name}#{q}"] = p
            colors = [(30, 30, 30) if "#" not in n else COLORS["tangential"] for n in dots]
            img = render(head.mesh, view=view, size=size, points=dots, point_colors=colors, center=centre,
                         extent=extent, smooth=True)
            bgr = np.ascontiguousarray(img[..., ::-1])
            for m in ms:
                if m.type == "tangential":
                    continue
                xy = _project(np.array([lm[n] for n in m.landmarks]), centre, extent, view, size)
                col = COLORS[m.type][::-1]
                for a, b in zip(xy[:-1], xy[1:]):
                    cv2.line(bgr, tuple(int(round(v)) for v in a), tuple(int(round(v)) for v in b), col, 1, cv2.LINE_AA)
            for n, p in zip(names, _project(P, centre, extent, view, size)):
                if isinstance(view, str) and (view == "front" or n.endswith("_l") or n.startswith("ear_l") or "_" not in n):
                    cv2.putText(bgr, n.replace("ear_l_", ""), (int(p[0]) + 4, int(p[1]) - 4), cv2.FONT_HERSHEY_PLAIN, 0.9, (20, 20, 20), 1,
                                cv2.LINE_AA)
            y = 40  # below the montage's title
            for t, c in COLORS.items():
                cv2.putText(bgr, t, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, c[::-1], 1, cv2.LINE_AA)
                y += 16
            tiles.append(bgr[..., ::-1].copy())
        titles = [f"{feature}: side", f"{feature}: from behind"] if feature == "ears" else [f"{feature}: front", f"{feature}: profile"]
        paths.append(save_png(out / f"measurements_{feature}.png", montage(tiles, columns=2, titles=titles)))
    return paths


def edit_picture(model, start_path: str, out: Path, edits: list[tuple[str, float]]) -> Path:
    from facefit.generic import load_generic_head
    from facefit.mesh import Mesh
    from facefit.model.heads import read_head
    from facefit.render import montage, render, save_png

    head = load_generic_head()
    person = read_head(start_path)
    V0 = person.model_vertices
    q0 = model.measure(V0)
    centre = V0[list(head.points("landmarks").values())].mean(0)
    view = np.array([0.55, 0.05, 0.85])
    top, bottom, titles = [], [], []
    top.append(render(Mesh(V0, head.faces), view=view, size=(300, 300), center=centre, extent=EXTENT, smooth=True))
    bottom.append(render(Mesh(V0, head.faces), view="front", size=(300, 300), center=centre, extent=EXTENT, smooth=True))
    titles += ["start (three-quarter)", "start (front)"]
    edit_titles, maps = [], []
    for name, delta in edits:
        j = model.index(name)
        value = float(q0[j] + delta)
        syn = model.synthesize({name: value}, start=V0)
        top.append(render(Mesh(syn.vertices, head.faces), view=view, size=(300, 300), center=centre, extent=EXTENT,
                          smooth=True))
        d = np.linalg.norm(syn.vertices - V0, axis=1)
        fd = d[head.faces].mean(1)
        c = np.clip(fd / HEAT_MM, 0, 1)  # one scale for every edit
        fc = np.stack([0.85 * np.ones_like(c), 0.85 * (1 - c), 0.85 * (1 - c)], 1)
        maps.append(render(Mesh(syn.vertices, head.faces), view="front", size=(300, 300), center=centre, extent=EXTENT,
                           face_colors=fc))
        unit = model.catalog[j].unit
        edit_titles.append(f"{name} {q0[j]:.1f}->{syn.achieved[name]:.1f} {unit}")
        maps_title = f"moved (red {HEAT_MM:g} mm): max {d.max():.1f}"
        edit_titles.append(maps_title)
    tiles = [top[0]] + top[1:] + [bottom[0]] + maps
    names = [titles[0]] + edit_titles[0::2] + [titles[1]] + edit_titles[1::2]
    return save_png(out / "model_edit.png", montage(tiles, columns=len(top), titles=names))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("--out", required=True)
    ap.add_argument("--start", help="a fit folder to edit (the paper's Fig. 18)")
    args = ap.parse_args()
    from facefit.model.shape_model import ShapeModel

    model = ShapeModel.load(args.model)
    out = Path(args.out)
    for p in measurement_pictures(model, out):
        print(p)
    if args.start:
        edits = [("nose.width", 5.0), ("nose.bridge_inclination", -8.0), ("mouth.width", -6.0), ("chin.height", 6.0),
                 ("eyes.intercanthal_width", -3.0)]
        print(edit_picture(model, args.start, out, edits))
    return 0


if __name__ == "__main__":
    sys.exit(main())
