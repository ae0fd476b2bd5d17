"""`facefit texture FIT --scan SCAN --out DIR [--ear-points FILE] [--units auto|mm|cm|m]`: the full-head
cylindrical texture and the ear textures of a fit already made (paper section 6). Writes head.obj,
head.mtl, head_texture.png, ear_l.png / ear_r.png, eye_l.png / eye_r.png, head.glb, head_colours.ply and
texture.json into DIR.

`facefit texture DB [--workers W] [--force]`: FIT a database folder: every ok fit DB/fits/<id>/ is
textured with its own scan into DB/textures/<id>/ (the same files) through the stage runner
(texture/batch.py: cached, claimed, recorded in the catalog)."""
from __future__ import annotations

import sys
import time


def add_arguments(parser) -> None:
    parser.add_argument("fit", help="a folder written by `facefit fit` (fit.npz, report.json), or a database folder: "
                        "then every ok fit is textured into DB/textures/<id>/")
    parser.add_argument("--scan", help="the scan the fit was made from, with its colour image (one fit: required)")
    parser.add_argument("--out", help="output folder (one fit: required; may be the fit's own folder)")
    parser.add_argument("--ear-points", dest="ear_points",
                        help="JSON file with ear feature points in the colour image (default: found from the fit; see docs/ears_and_morph.md)")
    parser.add_argument("--units", default="auto", choices=["auto", "mm", "cm", "m"],
                        help="units of the scan (default: those the fit recorded, else declared or detected)")
    parser.add_argument("--workers", type=int, default=None,
                        help="database: worker processes (default: [pipeline] workers, 0 there: every CPU)")
    parser.add_argument("--dask-scheduler", metavar="ADDRESS", default=None,
                        help="database: run the textures on a dask.distributed cluster at ADDRESS")
    parser.add_argument("--force", action="store_true", help="database: texture every fit again, even when cached")


def texture_one(fit, scan_path, out, units: str, ear_points_path=None, scan=None, info=None, extra_files=None) -> dict:
    """Check, texture and write (the shared body of `texture` and `process`). Returns the report."""
    from ..config import load_config
    from ..errors import FacefitError
    from ..io import read_scan
    from .head import (
        check_fit_uv,
        check_out_dir,
        check_scan_image,
        check_scan_matches_fit,
        save_textured_head,
        staged_output,
        stderr,
        texture_config,
        texture_fit,
    )

    cfg = load_config()
    tc = texture_config(cfg)
    out = check_out_dir(out)
    check_fit_uv(fit.uv)
    t0 = time.perf_counter()
    if scan is None:
        if units == "auto":
            units = (fit.report.get("scan") or {}).get("units", "auto")
        scan, info = read_scan(scan_path, units=units)
    t_read = time.perf_counter() - t0
    image = check_scan_image(scan, scan_path, tc, warn=stderr)
    check_scan_matches_fit(fit, scan, scan_path)
    ear_points = None
    if ear_points_path:
        if image is None:
            raise FacefitError("--ear-points needs the scan's colour image, and the scan has none")
        from .ears import read_ear_points

        ear_points = read_ear_points(ear_points_path, image.shape)
    corner_uv = (info or {}).get("corner_uv")  # an OBJ scan's uv per face corner, where it has seams
    result = texture_fit(fit, scan, image, cfg, ear_points, corner_uv=corner_uv)
    result.report["scan"] = {"path": str(scan_path), "image": None if image is None else [int(image.shape[1]), int(image.shape[0])]}
    result.report["seconds"]["read_scan"] = round(t_read, 4)
    t1 = time.perf_counter()
    with staged_output(out) as stage:
        if extra_files is not None:
            extra_files(stage)
        save_textured_head(stage, fit, result, units=info["units"])
        result.report["seconds"]["write"] = round(time.perf_counter() - t1, 4)
        from ..pipeline.cache import atomic_write_json

        atomic_write_json(stage / "texture.json", result.report)
    return result.report


def run_database(args) -> int:
    """`facefit texture DB`: every ok fit of the database, through the stage runner."""
    from ..errors import FacefitError, check
    from ..pipeline.executors import default_workers
    from .batch import summary_text, texture_database

    if args.scan or args.out or args.ear_points:
        raise FacefitError(f"{args.fit} is a database: its fits are textured with their own scans into "
                           f"{args.fit}/textures/<id>/; drop --scan, --out and --ear-points")
    check(args.workers is None or args.workers >= 1, f"--workers {args.workers}: give 1 or more worker processes")
    summary = texture_database(args.fit, workers=default_workers(args.workers), dask_scheduler=args.dask_scheduler,
                               force=args.force, units=args.units)
    print(summary_text(summary))
    return 1 if summary.failed else 0


def run(args) -> int:
    from ..errors import FacefitError
    from ..pipeline.layout import DatabaseLayout
    from ..register.fit import FitResult

    if DatabaseLayout(args.fit).is_database():
        return run_database(args)
    if not args.scan or not args.out:
        raise FacefitError(f"texture {args.fit} needs --scan SCAN and --out DIR (or give a database folder to texture "
                           "all its fits)")
    if args.workers is not None or args.force or args.dask_scheduler:
        raise FacefitError("--workers, --dask-scheduler and --force are for a database folder: drop them for one fit")
    fit = FitResult.load(args.fit)
    rep = texture_one(fit, args.scan, args.out, args.units, args.ear_points)
    t = rep["texture"]
    ears = rep.get("ears", {})
    print(f"texture {args.fit}: {t.get('seen_texels', 0)} texels from the scan, {t.get('filled_texels', 0)} filled, "
          f"{t.get('removed_texels', 0)} cap/hair removed; ears: {', '.join(ears.get('sides', [])) or 'none'} "
          f"in {rep['seconds']['texture']:.2f} s -> {args.out}", file=sys.stderr)
    light = t.get("lighting") or {}
    if light.get("done"):
        lo, hi = light["seen_shading_p1_p99"]
        print(f"  lighting removed: shading {lo:.2f}-{hi:.2f} over the seen texels (1-99 %), "
              f"skin log-brightness spread {light['log_brightness_sd_before']:.3f} -> {light['log_brightness_sd_after']:.3f}"
              + (f", the scanner's lamp {light['scanner_lamp_gain']:.2f}" if light.get("scanner_lamp") else ""),
              file=sys.stderr)
    if not ears.get("done", True):
        print(f"  note: no ear textures ({ears.get('reason')})", file=sys.stderr)
    return 0
