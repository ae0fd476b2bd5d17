"""`facefit fit SCAN --out DIR [--landmarks FILE] [--units auto|mm|cm|m] [--method facefit|paper]`:
fit the generic head to one scan and write fit.ply, landmarks.json, report.json and fit.npz."""
from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

from .batch_config import METHODS, UNITS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scan", help="the scan: any mesh or point cloud facefit.io.read_scan takes")
    parser.add_argument("--out", required=True, help="output folder (fit.ply, landmarks.json, report.json, fit.npz)")
    parser.add_argument("--landmarks", help="JSON / MeshLab .pp / CSV file with any subset of named points "
                                            "(Farkas names or the model's feature-point names)")
    parser.add_argument("--units", default="auto", choices=UNITS,
                        help="units of the scan (default: declared by the file or detected from its size)")
    parser.add_argument("--method", default="facefit", choices=METHODS,
                        help="facefit: regularised fit with binding (default); paper: RBF + closest points")


def run(args: argparse.Namespace) -> int:
    from ..errors import check
    from ..pipeline.cache import check_writable_folder

    check(Path(args.scan).is_file(), f"scan {args.scan} not found: give an existing mesh or point-cloud file")
    if args.landmarks:
        check(Path(args.landmarks).is_file(), f"--landmarks {args.landmarks} not found: give an existing file")
    # new, or existing (its fit files are replaced); made by result.save, so a refused scan leaves no folder behind
    out = check_writable_folder(args.out, "--out", make=False)
    from ..config import load_config, section
    from ..io.background import read_scan_in_background

    cfg = load_config()
    t_imports = time.perf_counter()
    # the colour image is decoded only for the colour evidence (feature points); the fit writes uv, never
    # the image. The scan is read and cleaned by a child process while this one imports Open3D and SciPy
    # (forked before them: Open3D starts threads)
    # the colour image is decoded here, not by the child: OpenCV's import would lengthen the reading
    reading = read_scan_in_background(args.scan, then=_cleanup_for_fit(cfg), units=args.units,
                                      texture="defer" if section(cfg, "register.evidence").enabled else False)
    import open3d  # noqa: F401  (~0.5 s of shared libraries: timed apart from the fit's own steps)
    import scipy.sparse.linalg  # noqa: F401

    from ..pipeline.cache import atomic_write_json
    from .fit import fit_scan, load_fit_resources

    if args.method == "facefit":
        load_fit_resources(cfg)  # the generic head, the shape prior, the steps' modules: while the child works
    t0 = time.perf_counter()
    t_imports = t0 - t_imports
    scan, info = reading.result()
    t_read = time.perf_counter() - t0  # the wait for the reading left after the imports
    scan, cleaned = _with_texture(scan, info, reading.then)
    landmarks = None
    if args.landmarks:
        from ..io.landmarks import landmarks_to_mm, read_landmarks

        raw, lm_units = read_landmarks(args.landmarks)
        # a file that does not say its units is in the scan's frame and units
        landmarks = landmarks_to_mm(raw, lm_units or info["units"])
    result = fit_scan(scan, landmarks, cfg, method=args.method, cleaned=cleaned)
    result.report["scan"] = {"path": str(args.scan), "units": info["units"], "format": info.get("format"),
                             "units_detected": info.get("units_detected")}
    result.report["seconds"]["read"] = round(t_read, 4)
    if reading.in_child:  # read (and cleaned) beside the imports: "read" is the wait left after them
        result.report["seconds"]["read_in_background"] = round(reading.seconds, 4)
        if reading.then is not None:
            result.report["seconds"]["cleanup"] = round(reading.then_seconds, 4)
    t1 = time.perf_counter()
    result.report["seconds"]["write"] = 0.0
    result.save(out, units=info["units"])
    result.report["seconds"]["write"] = round(time.perf_counter() - t1, 4)
    result.report["seconds"]["command"] = round(time.perf_counter() - t0, 4)  # read .. write
    result.report["seconds"]["imports"] = round(t_imports, 4)
    result.report["peak_memory_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
    atomic_write_json(out / "report.json", result.report)  # with the write time
    conf = result.report["confidence"]
    print(f"fit {args.scan}: {result.report['bound']}/{result.report['vertices']} vertices bound, "
          f"{result.report['foldovers']} fold-overs, confidence {conf['value']} ({conf['level']}) "
          f"in {result.report['seconds']['command']:.2f} s -> {args.out}")
    for reason in conf["reasons"]:
        print(f"  note: {reason}", file=sys.stderr)
    _print_input_warnings(result.report)
    return 0


def _with_texture(scan, info: dict, cleaned):
    """(scan, cleaned) with the colour image the reading named (read_scan's texture="defer") decoded and
    given to both: the cleaned mesh shares the scan's texture as the cleanup made it (cleanup.CleanedScan
    or None)."""
    import dataclasses

    from ..io.meshes import attach_texture

    textured = attach_texture(scan, info)
    if textured is scan:
        return scan, cleaned
    if cleaned is not None:
        cleaned = dataclasses.replace(cleaned, mesh=dataclasses.replace(cleaned.mesh, texture=textured.texture))
    return textured, cleaned


def _cleanup_for_fit(cfg: dict):
    """The fit's cleanup (cleanup.clean_for_fit) as the reading process's next step: f(mesh, info) ->
    CleanedScan, or None for a scan whose decimated copy the fit cleans ([scan_resolution])."""
    from .config import fit_config
    from .decimate import needs_decimation

    fc = fit_config(cfg)

    def clean(mesh, info):
        from ..cleanup import clean_for_fit

        return None if needs_decimation(mesh, cfg) else clean_for_fit(mesh, fc.register.cleanup, fc.cleanup)

    return clean


def _print_input_warnings(report: dict) -> None:
    """Problems with the given landmarks on the screen, not only in report.json (register/notices.py;
    kept apart from the command's own output, realfaces' addition)."""
    from .notices import input_warnings

    for line in input_warnings(report):
        print(f"  warning: {line}", file=sys.stderr)
