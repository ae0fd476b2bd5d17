#!/usr/bin/env python3
"""Ear textures: time per ear and texture quality against the true albedo on simulated scans.

    python tools/bench_ears.py --db DB --fits FITS [--repeats 5]

DB: a `facefit make-db` database (scans/<id>/scan.obj, truth/<id>/albedo.png); FITS/<id>: `facefit fit`
outputs of its scans (fitted here when missing). For every ear, each way of texturing it (auto: the
configured choice; scan: forced to the subject's own pixels; skin: forced to the skin-tone ear) is
compared with the truth: the ear's faces are sampled at 6 barycentric points each, the texture there
against the true albedo at the same points (MakeHuman uv of the generic head). Error: mean absolute
RGB difference (0-255) after one gain per ear (the scan image is lit, the albedo is not)."""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

BARY = np.array([[1, 1, 1], [4, 1, 1], [1, 4, 1], [1, 1, 4], [2, 2, 1], [1, 2, 2]], float)
BARY /= BARY.sum(1, keepdims=True)


def ear_error(ear, head, albedo: np.ndarray) -> tuple[float, float]:
    """(mean |RGB| error raw, after one least-squares gain) of an EarTexture against the albedo."""
    from facefit.texture.morph import sample_bilinear

    ours = sample_bilinear(ear.image, np.einsum("bj,fjk->fbk", BARY, ear.face_uv).reshape(-1, 2))
    truth = sample_bilinear(albedo, np.einsum("bj,fjk->fbk", BARY, head.face_uv[ear.faces]).reshape(-1, 2))
    gain = float((ours * truth).sum() / max((ours * ours).sum(), 1e-9))
    return float(np.abs(ours - truth).mean()), float(np.abs(gain * ours - truth).mean())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True)
    ap.add_argument("--fits", required=True)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    from facefit.config import load_config, section
    from facefit.generic import load_generic_head
    from facefit.io import read_scan
    from facefit.io.meshes import read_image_rgb
    from facefit.register.fit import FitResult, fit_scan
    from facefit.texture.ears import ear_textures

    cfg = section(load_config(), "texture.ears")
    variants = {"auto": cfg, "scan": dataclasses.replace(cfg, min_seen_fraction=0.0, min_view_cos=0.0, fallback="skin"),
                "skin": dataclasses.replace(cfg, min_seen_fraction=1.0, min_view_cos=1.0, fallback="skin")}
    head = load_generic_head()
    db = Path(args.db)
    rows, times = [], []
    for scan_dir in sorted((db / "scans").iterdir()):
        sid = scan_dir.name
        scan, _ = read_scan(scan_dir / "scan.obj")
        fdir = Path(args.fits) / sid
        if not (fdir / "fit.npz").is_file():
            fit_scan(scan, None, load_config()).save(fdir)
        fit = FitResult.load(fdir)
        albedo = read_image_rgb(db / "truth" / sid / "albedo.png")
        ear_textures(fit, scan, scan.texture, cfg)  # warm caches (generic head, ear topology)
        t = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            ear_textures(fit, scan, scan.texture, cfg)
            t.append((time.perf_counter() - t0) / 2)
        times.append(float(np.median(t)))
        for name, c in variants.items():
            for ear in ear_textures(fit, scan, scan.texture, c):
                raw, gained = ear_error(ear, head, albedo)
                rows.append((sid, ear.side, name, ear.report["mode"], ear.report.get("seen_fraction", 0.0), raw, gained))
    print(f"time per ear (median of {args.repeats}, both ears / 2): median {np.median(times) * 1000:.1f} ms, "
          f"max {max(times) * 1000:.1f} ms over {len(times)} scans")
    print(f"{'scan':8s} {'ear':3s} {'variant':7s} {'mode':6s} {'seen':>5s} {'err':>6s} {'err(gain)':>9s}")
    for sid, side, name, mode, seen, raw, gained in rows:
        print(f"{sid:8s} {side:3s} {name:7s} {mode:6s} {seen:5.2f} {raw:6.1f} {gained:9.1f}")
    for name in variants:
        e = [r[6] for r in rows if r[2] == name]
        print(f"{name:7s}: mean error after gain {np.mean(e):.1f} (0-255) over {len(e)} ears")
    return 0


if __name__ == "__main__":
    sys.exit(main())
