"""`facefit process SCAN --out DIR [--landmarks FILE] [--units ...] [--ear-points FILE]`: fit + texture +
ears in one go. DIR gets everything `facefit fit` writes (fit.ply, landmarks.json, report.json,
fit.npz) and everything `facefit texture` writes (head.obj, head.mtl, head_texture.png, ear PNGs,
head.glb, head_colours.ply, texture.json); nothing of it when a step fails."""
from __future__ import annotations

import sys
import time


def add_arguments(parser) -> None:
    parser.add_argument("scan", help="the scan with its colour image: any mesh facefit.io.read_scan takes")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--landmarks", help="JSON / MeshLab .pp / CSV file with any subset of named points")
    parser.add_argument("--units", default="auto", choices=["auto", "mm", "cm", "m"],
                        help="units of the scan (default: declared by the file or detected from its size)")
    parser.add_argument("--method", default="facefit", choices=["facefit", "paper"], help="the fit's method (see facefit fit)")
    parser.add_argument("--ear-points", dest="ear_points", help="JSON file with the 14 ear feature points per ear")


def run(args) -> int:
    from ..config import load_config
    from ..io import read_scan
    from ..register.fit import fit_scan
    from .head import check_out_dir, check_scan_image, stderr, texture_config
    from .texture_cmd import texture_one

    t0 = time.perf_counter()
    out = check_out_dir(args.out)
    scan, info = read_scan(args.scan, units=args.units)
    # the colour image is checked before the fit's seconds are spent
    check_scan_image(scan, args.scan, texture_config(), warn=lambda m: None)
    landmarks = None
    if args.landmarks:
        from ..io.landmarks import landmarks_to_mm, read_landmarks

        raw, lm_units = read_landmarks(args.landmarks)
        landmarks = landmarks_to_mm(raw, lm_units or info["units"])
    t1 = time.perf_counter()
    fit = fit_scan(scan, landmarks, load_config(), method=args.method)
    fit.report["scan"] = {"path": str(args.scan), "units": info["units"], "format": info.get("format"),
                          "units_detected": info.get("units_detected")}
    fit.report["seconds"]["read"] = round(t1 - t0, 4)
    rep = texture_one(fit, args.scan, out, info["units"], args.ear_points, scan=scan, info=info,
                      extra_files=lambda stage: fit.save(stage, units=info["units"]))
    conf = fit.report["confidence"]
    t = rep["texture"]
    print(f"process {args.scan}: fit {fit.report['bound']}/{fit.report['vertices']} vertices bound, confidence "
          f"{conf['value']} ({conf['level']}); texture {t.get('seen_texels', 0)} texels from the scan, "
          f"{t.get('filled_texels', 0)} filled; ears: {', '.join(rep.get('ears', {}).get('sides', [])) or 'none'}; "
          f"{time.perf_counter() - t0:.2f} s -> {args.out}", file=sys.stderr)
    for reason in conf["reasons"]:
        stderr(f"  note: {reason}")
    return 0
