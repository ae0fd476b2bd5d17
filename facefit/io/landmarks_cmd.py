"""`facefit landmarks edit|convert`: pick named landmarks on a scan (Open3D window) or convert files.

edit: Open3D's VisualizerWithEditing shows the scan; shift+click picks a vertex, shift+right-click
undoes; the names are asked for in order and printed as you go; closing the window (q) saves.
The picked vertex indices -> named landmarks step is `landmarks_from_picks` (tested without a display).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import FacefitError
from .landmarks import landmarks_from_picks, read_landmark_groups, read_landmarks, write_landmarks
from .units import UNIT_SCALE_MM

if TYPE_CHECKING:
    from ..mesh import Mesh


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="landmarks_command", metavar="{edit,convert}")
    e = sub.add_parser("edit", help="pick named landmarks on a scan (needs a display)")
    e.add_argument("scan", help="scan file")
    names = e.add_mutually_exclusive_group()
    names.add_argument("--names", help="comma-separated landmark names to pick in order, e.g. n,prn,sn")
    names.add_argument("--model-names", action="store_true", help="the generic head's landmark names")
    e.add_argument("--init", help="existing landmark file: its names (if no --names) and positions of points not picked")
    e.add_argument("--units", default="auto", choices=["auto", "mm", "cm", "m"], help="units of SCAN")
    e.add_argument("--out", required=True, help="output landmark file (.pp, .json or .csv), in the scan's units")
    c = sub.add_parser("convert", help="convert a landmark file between .json, .pp and .csv")
    c.add_argument("input", help="landmark file (.json, .pp, .csv)")
    c.add_argument("output", help="landmark file (.json, .pp, .csv)")
    c.add_argument("--units", choices=["mm", "cm", "m"],
                   help="units of INPUT when the file does not say (and the label written)")
    c.add_argument("--to-units", choices=["mm", "cm", "m"], help="scale the coordinates to these units")


def run(args: argparse.Namespace) -> int:
    cmd = getattr(args, "landmarks_command", None)
    if cmd == "convert":
        return run_convert(args)
    if cmd == "edit":
        return run_edit(args)
    raise FacefitError("landmarks needs a subcommand: `facefit landmarks edit ...` or `facefit landmarks convert ...`")


def run_convert(args: argparse.Namespace) -> int:
    lm, units = read_landmarks(args.input, units=args.units)
    if units is None:
        raise FacefitError(f"{args.input} does not say its units: pass --units mm|cm|m")
    if args.to_units and args.to_units != units:
        s = UNIT_SCALE_MM[units] / UNIT_SCALE_MM[args.to_units]
        lm = {k: v * s for k, v in lm.items()}
        units = args.to_units
    # groups travel with JSON; other formats hold the names only
    write_landmarks(args.output, lm, units=units, groups=read_landmark_groups(args.input) or None)
    print(f"wrote {len(lm)} landmarks ({units}) to {args.output}")
    return 0


def model_landmark_names() -> list[str]:
    """The generic head's landmark names (annotation file), in its order."""
    from ..generic import load_generic_head

    try:
        names = list(load_generic_head().points("landmarks"))
    except (FacefitError, KeyError, FileNotFoundError, AttributeError) as exc:
        raise FacefitError(f"the generic head has no landmark annotations yet ({exc}): pass --names") from exc
    if not names:
        raise FacefitError("the generic head has no landmark names: pass --names")
    return names


def requested_names(args: argparse.Namespace, init: dict | None) -> list[str]:
    if args.names:
        names = [n.strip() for n in args.names.split(",") if n.strip()]
    elif args.model_names:
        names = model_landmark_names()
    elif init:
        names = list(init)
    else:
        raise FacefitError("no landmark names: pass --names n,prn,... or --model-names or --init FILE")
    if not names:
        raise FacefitError("--names is empty: give comma-separated landmark names")
    return names


def run_edit(args: argparse.Namespace) -> int:
    from .meshes import read_scan

    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise FacefitError("landmarks edit needs a display ($DISPLAY is not set): run it on a desktop or under xvfb-run")
    out = Path(args.out)
    if out.suffix.lower() not in (".pp", ".json", ".csv"):
        raise FacefitError(f"--out {out}: use a .pp, .json or .csv file")
    mesh, info = read_scan(args.scan, units=args.units)
    scale = info["scale_to_mm"]
    init = None
    if args.init:
        lm, u = read_landmarks(args.init, units=info["units"])
        init = {k: v * UNIT_SCALE_MM[u] for k, v in lm.items()}  # mm, like the mesh
    names = requested_names(args, init)
    picked = pick_vertices(mesh, names)
    lm_mm = landmarks_from_picks(mesh.vertices, picked, names, init=init)
    write_landmarks(out, {k: v / scale for k, v in lm_mm.items()}, units=info["units"])
    print(f"wrote {len(lm_mm)} landmarks ({info['units']}) to {out}")
    return 0


def pick_vertices(mesh: Mesh, names: list[str]) -> list[int]:
    """Open the picking window; returns the picked vertex indices (in pick order)."""
    import open3d as o3d

    print("shift+click picks a vertex, shift+right-click undoes the last pick; press q when done.")
    print("pick, in this order:")
    for k, name in enumerate(names, start=1):
        print(f"  {k:2d}. {name}")
    # picking works on a point cloud (on a TriangleMesh shift+click picks nothing): the scan's vertices,
    # coloured from its texture or vertex colours and lit by its normals
    geom = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(mesh.vertices))
    colors = mesh.vertex_colors
    if colors is None and mesh.uv is not None and mesh.texture is not None:
        h, w = mesh.texture.shape[:2]
        px = np.clip((mesh.uv[:, 0] * (w - 1)).round().astype(int), 0, w - 1)
        py = np.clip(((1.0 - mesh.uv[:, 1]) * (h - 1)).round().astype(int), 0, h - 1)
        colors = mesh.texture[py, px, :3] / 255.0
    if colors is not None:
        geom.colors = o3d.utility.Vector3dVector(colors)
    if not mesh.is_point_cloud:
        geom.normals = o3d.utility.Vector3dVector(mesh.vertex_normals())
    vis = o3d.visualization.VisualizerWithEditing()
    if not vis.create_window(window_name=f"facefit landmarks: pick {', '.join(names[:4])}...", width=1280, height=900):
        raise FacefitError("could not open an Open3D window: run on a desktop or under xvfb-run")
    vis.add_geometry(geom)
    # the blocking run(): polling VisualizerWithEditing in our own loop segfaults (Open3D issue 4378)
    vis.run()
    picked = list(vis.get_picked_points())
    vis.destroy_window()
    if len(picked) > len(names):
        print(f"{len(picked)} points picked for {len(names)} names: the extra ones are ignored", file=sys.stderr)
        picked = picked[: len(names)]
    return [int(i) for i in np.asarray(picked, np.int64)]
