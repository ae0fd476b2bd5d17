"""`facefit clean SCAN --out CLEANED [--units ...]`: clean one scan (facefit.cleanup) and write it with
its report (CLEANED.json); the cleaned scan keeps the input's units."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .errors import FacefitError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scan", help="scan file (.obj with .mtl/texture, .ply, .stl, .off, .glb, .pcd, .xyz)")
    p.add_argument("--out", required=True, help="cleaned scan (format by extension); the report goes to OUT.json")
    p.add_argument("--units", default="auto", choices=["auto", "mm", "cm", "m"],
                   help="units of SCAN (default: declared by the file or detected from the head's size)")


def run(args: argparse.Namespace) -> int:
    from .cleanup import clean_scan, format_report
    from .io import write_mesh
    from .io.meshes import read_scan
    from .pipeline.cache import atomic_write_text, check_writable_folder

    out = Path(args.out)
    report_path = out.with_suffix(".json")
    if out.suffix.lower() == ".json":
        raise FacefitError(f"--out {out} is the report's name: give a mesh file (.obj, .ply, ...)")
    if out.is_dir():
        raise FacefitError(f"--out {out} is a folder: give a mesh file name (.obj, .ply, ...)")
    check_writable_folder(out.parent if str(out.parent) else ".", "--out's folder")
    mesh, info = read_scan(args.scan, units=args.units, allow_nonfinite=True)
    cleaned, report = clean_scan(mesh)
    report["scan"] = str(args.scan)
    report["units"] = info["units"]
    written = write_mesh(out, cleaned, units=info["units"])  # the same units as the input
    report["written"] = [str(p) for p in written]
    atomic_write_text(report_path, json.dumps(report, indent=1) + "\n")
    print(format_report(report))
    print(f"wrote {out} ({info['units']}) and {report_path}", file=sys.stderr)
    return 0
