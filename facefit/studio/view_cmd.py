"""`facefit view PATH [--scan SCAN] [--layers NAMES] [--index K | --id ID] [--screenshot PNG]`: the Open3D
visualizer for inspection.

PATH is a scan file, a fit folder (the fit over its scan: bound / unbound colouring, the scan's texture
on the fit, landmarks as spheres), a textured head (`facefit texture`/`process`/`synthesize --texture`
folder), a synthesised head, or a database (its fits one after the other: N / B). Keys toggle the
layers (F fit or head, T texture, S scan, L landmarks; H lists them). --screenshot renders headlessly
(EGL, no display) and exits."""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import FacefitError


def add_arguments(parser) -> None:
    parser.add_argument("path", metavar="PATH", help="a scan file, a fit / texture / process / synthesize folder, or a "
                        "database folder")
    parser.add_argument("--scan", metavar="SCAN", help="the scan a fit was made from (default: the one its report "
                        "names, or DB/scans/<id>/ for a database's fit)")
    parser.add_argument("--units", default="auto", choices=["auto", "mm", "cm", "m"], help="units of a scan file")
    parser.add_argument("--layers", metavar="NAMES", help="comma-separated layers shown at start (fit, texture, scan, "
                        "landmarks, head; default: each kind's own)")
    parser.add_argument("--index", type=int, default=None, metavar="K", help="a database's K-th fit (from 0) to start at")
    parser.add_argument("--id", default=None, metavar="ID", help="a database's fit to start at, by its id")
    parser.add_argument("--screenshot", metavar="PNG", help="render headlessly into PNG and exit (no window)")


def run(args) -> int:
    from .state import check_file_target
    from .view import describe, render_item, run_window, set_visible, view_config, view_items

    cfg = view_config()
    shot = Path(args.screenshot) if args.screenshot else None
    if shot is not None:
        if shot.suffix.lower() != ".png":
            raise FacefitError(f"--screenshot {shot}: give a .png file")
        check_file_target(shot, "--screenshot")
    kind, items = view_items(args.path, cfg, args.scan, args.units)
    if shot is None and sys.platform.startswith("linux"):
        import os

        if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
            raise FacefitError("facefit view needs a display ($DISPLAY is not set): run it on a desktop or under "
                               "xvfb-run, or give --screenshot PNG")
    start = 0
    if args.id is not None:
        labels = [label for label, _ in items]
        if args.id not in labels:
            raise FacefitError(f"--id {args.id} is not in {args.path}: it has {', '.join(labels[:5])}"
                               f"{', ...' if len(labels) > 5 else ''}")
        start = labels.index(args.id)
    elif args.index is not None:
        if not 0 <= args.index < len(items):
            raise FacefitError(f"--index {args.index}: {args.path} has {len(items)} items (0 to {len(items) - 1})")
        start = args.index
    layers = [n.strip() for n in args.layers.split(",") if n.strip()] if args.layers else None
    if shot is not None:
        from ..render import save_png

        item = items[start][1]()
        set_visible(item, layers)
        save_png(shot, render_item(item, cfg))
        print(f"{shot}: {kind}; {describe(item)}")
        return 0
    run_window(items[start:] + items[:start], cfg, layers)
    return 0
