#!/usr/bin/env python
"""Measure the full-head texture on simulated scans with ground truth (facefit make-db).

    python tools/bench_texture.py --db DB [--fits FITS] [--limit 4] [--variants facefit,paper] [--no-lone] [--out FILE.md]

For each scan of DB (its fit read from FITS/<id>/ or DB/fits/<id>/, else made and kept there):
- PSNR (dB, colours in 0..1) of the texture's seen texels (read from the scan, truly skin) against
  the true albedo at the texel's point (the closest point of the true head, DB/truth/<id>/head.ply,
  in the generic topology, whose MakeHuman face uv address DB/truth/<id>/albedo.png); beside it the
  PSNR the scan's own colours reach against the same albedo (its skin vertices): shading and noise
  limit both;
- cap residue: the share of the texture's covered texels whose colour lies nearer the subject's cap
  or hair colour (under the scanner's light range) than its true albedo there;
- seams: the mean colour step (0..255, RGB distance) between 4-neighbour texels across the
  seen/filled border and across the u seam, against the texture's own step between neighbours
  (beside the border: both texels on one side; beside the seam: the columns next to it);
- seconds per step: binding, fill (the texture), ears (when the ear step is in the build), measured
  in this process "in a batch" (the layout is warm; the first scan still pays the imports and first
  uses, so the mean is over the second and later scans when there are several), and "a lone
  command": `facefit texture FIT --scan SCAN --out TMP` run as its own process per scan, its
  texture.json's texture and ear seconds and its wall time (--no-lone skips it).
Variants: "facefit" (the configuration as shipped), "paper" (no skin detail, no gradient-domain
blend: the paper's Eq. 14-15 alone), "no-delight" (no shading removal), or "key:value+key:value"
(the shipped [texture] with those keys changed, e.g. delight_tone:lit+delight_normals:scan).
"best gain": the PSNR after one scalar gain that best matches the albedo (an image cannot tell the
light's strength from the albedo's: this scores the shading's pattern apart from its level). Prints a table; --out also writes it as markdown.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def measure(fit, scan, info, truth_dir: Path, cfg_all: dict, tcfg, corner_uv, time_ears: bool = True) -> dict:
    """One texture and its figures."""
    from facefit.texture.fill import ScanLookup, fill_texture
    from facefit.texture.head import bind_fit
    from facefit.texture.measure import texture_figures

    image = scan.texture
    c0 = time.process_time()
    t0 = time.perf_counter()
    lookup = ScanLookup.build(scan, image, corner_uv)
    binding = bind_fit(fit, lookup, image, tcfg)
    t_bind = time.perf_counter() - t0
    t0 = time.perf_counter()
    tex = fill_texture(fit.vertices, fit.faces, binding, lookup, tcfg)
    t_fill = time.perf_counter() - t0
    cpu = time.process_time() - c0

    out = texture_figures(fit, tex, scan, truth_dir, cfg_all["scanner"], tcfg)
    out["seconds_binding"] = t_bind
    out["seconds_fill"] = t_fill
    out["cpu_seconds"] = cpu
    out["steps"] = tex.report["seconds"]
    # the ear step (facefit.texture.ears), timed on its own
    try:
        from facefit.texture import ears
    except ImportError:
        ears = None
    if ears is None or not time_ears:
        out["seconds_ears"] = float("nan")
    else:
        t0 = time.perf_counter()
        ears.ear_textures(fit, scan, image, ears.ear_config(cfg_all))
        out["seconds_ears"] = time.perf_counter() - t0
    return out


def lone_command(fit_dir: Path, scan_path: Path) -> dict:
    """`facefit texture FIT --scan SCAN --out TMP` in a fresh process (what a user's single command
    pays: imports and first uses included). Returns its texture.json seconds and the wall time."""
    import json
    import os
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "facefit.cli", "texture", str(fit_dir), "--scan", str(scan_path), "--out",
                        str(Path(tmp) / "t")], check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        rep = json.loads((Path(tmp) / "t" / "texture.json").read_text())
    return {"texture": rep["seconds"]["texture"], "ears": rep.get("ears", {}).get("seconds", float("nan")), "wall": wall}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--db", type=Path, required=True, help="a database made by `facefit make-db`")
    p.add_argument("--fits", type=Path, default=None, help="folder of fits <id>/fit.npz (default DB/fits)")
    p.add_argument("--limit", type=int, default=4)
    p.add_argument("--variants", default="facefit,paper")
    p.add_argument("--out", type=Path, default=None, help="also write the table here (markdown)")
    p.add_argument("--no-lone", dest="lone", action="store_false", help="skip timing each scan as a lone command")
    args = p.parse_args(argv)

    from facefit.config import load_config
    from facefit.io import read_scan
    from facefit.register.fit import FitResult, fit_scan
    from facefit.texture.fill import texture_layout
    from facefit.texture.head import texture_config

    cfg_all = load_config()
    base_cfg = texture_config(cfg_all)
    variants = {"facefit": base_cfg, "paper": replace(base_cfg, detail=False, blend=False),
                "no-delight": replace(base_cfg, delight=False)}
    for name in args.variants.split(","):
        if name not in variants:  # "key:value+key:value": the shipped configuration with those [texture] keys changed
            try:
                kv = dict(part.split(":", 1) for part in name.split("+"))
                variants[name] = replace(base_cfg, **{k: type(getattr(base_cfg, k))(v) if not isinstance(getattr(base_cfg, k), bool)
                                                      else v.lower() == "true" for k, v in kv.items()})
            except (ValueError, AttributeError, TypeError) as e:
                p.error(f"variant {name!r}: give facefit, paper, no-delight or key:value+key:value of [texture] ({e})")
    texture_layout(base_cfg)  # cached once, as a command's first run does
    fits = args.fits or (args.db / "fits")
    ids = sorted(d.name for d in (args.db / "scans").iterdir() if d.is_dir())[: args.limit]
    rows, lone = [], []
    for sid in ids:
        scan_path = next((args.db / "scans" / sid).glob("scan.obj"))
        scan, info = read_scan(scan_path)
        fd = fits / sid
        if not (fd / "fit.npz").is_file():
            res = fit_scan(scan, None, cfg_all)
            res.report["scan"] = {"path": str(scan_path), "units": info["units"]}
            res.save(fd, units=info["units"])
        fit = FitResult.load(fd)
        if args.lone:
            lone.append(lone_command(fd, scan_path))
            print(f"{sid} a lone command: texture {lone[-1]['texture']:.3f} s, ears {lone[-1]['ears']:.3f} s, "
                  f"wall {lone[-1]['wall']:.2f} s", flush=True)
        corner_uv = info.get("corner_uv")
        for name in args.variants.split(","):
            r = measure(fit, scan, info, args.db / "truth" / sid, cfg_all, variants[name], corner_uv,
                        time_ears=name == args.variants.split(",")[0])
            r.update(id=sid, variant=name)
            rows.append(r)
            print(f"{sid} {name:8s} PSNR seen {r['psnr_seen']:.2f} dB (best gain {r['psnr_seen_gain']:.2f}; scan's own "
                  f"{r['psnr_scan']:.2f}, best gain {r['psnr_scan_gain']:.2f}), cap residue "
                  f"{r['cap_residue_pct']:.3f} %, border step {r['border_step']:.2f} vs own {r['border_own']:.2f} "
                  f"(skin {r['border_step_skin']:.2f} vs {r['border_own_skin']:.2f}), "
                  f"u seam {r['seam_step']:.2f} vs own {r['seam_own']:.2f}, filled {r['filled_pct']:.0f} %, "
                  f"binding {r['seconds_binding']:.3f} s, fill {r['seconds_fill']:.3f} s (CPU {r['cpu_seconds']:.3f} s)", flush=True)
    lines = ["| scan | variant | PSNR seen (dB) | scan's own (dB) | PSNR seen, best gain | scan's own, best gain | cap residue (%) | border step / own | skin border step / own | u seam step / own | filled (%) | binding (s) | fill (s) | CPU (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['id']} | {r['variant']} | {r['psnr_seen']:.2f} | {r['psnr_scan']:.2f} | {r['psnr_seen_gain']:.2f} | "
                     f"{r['psnr_scan_gain']:.2f} | {r['cap_residue_pct']:.3f} | "
                     f"{r['border_step']:.2f} / {r['border_own']:.2f} | {r['border_step_skin']:.2f} / {r['border_own_skin']:.2f} | "
                     f"{r['seam_step']:.2f} / {r['seam_own']:.2f} | {r['filled_pct']:.0f} | {r['seconds_binding']:.3f} | {r['seconds_fill']:.3f} | "
                     f"{r['cpu_seconds']:.3f} |")
    for name in args.variants.split(","):
        rs = [r for r in rows if r["variant"] == name]
        if rs:
            m = {k: float(np.mean([r[k] for r in rs])) for k in ("psnr_seen", "psnr_scan", "psnr_seen_gain", "psnr_scan_gain",
                                                                  "cap_residue_pct", "border_step",
                                                                  "border_own", "border_step_skin", "border_own_skin",
                                                                  "seam_step", "seam_own", "filled_pct",
                                                                  "seconds_binding", "seconds_fill", "cpu_seconds")}
            lines.append(f"| mean | {name} | {m['psnr_seen']:.2f} | {m['psnr_scan']:.2f} | {m['psnr_seen_gain']:.2f} | "
                         f"{m['psnr_scan_gain']:.2f} | {m['cap_residue_pct']:.3f} | "
                         f"{m['border_step']:.2f} / {m['border_own']:.2f} | {m['border_step_skin']:.2f} / {m['border_own_skin']:.2f} | "
                         f"{m['seam_step']:.2f} / {m['seam_own']:.2f} | "
                         f"{m['filled_pct']:.0f} | {m['seconds_binding']:.3f} | {m['seconds_fill']:.3f} | {m['cpu_seconds']:.3f} |")
    import os

    steps = [k for k in rows[0]["steps"] if k not in ("layout", "total")] if rows else []
    for name in args.variants.split(","):
        rs = [r for r in rows if r["variant"] == name]
        if len(rs) > 1:
            rs = rs[1:]  # in a batch: the first scan of this process paid the imports and first uses
        if rs:
            lines.append("")
            lines.append(f"{name}, in a batch ({len(rs)} scans): binding + fill "
                         f"{np.mean([r['seconds_binding'] + r['seconds_fill'] for r in rs]):.3f} s; mean seconds per step of the fill: " + ", ".join(
                f"{k} {np.mean([r['steps'].get(k, 0.0) for r in rs]):.3f}" for k in steps)
                + ("" if np.isnan([r["seconds_ears"] for r in rs]).all() else
                   f"; ears (both, ears.ear_textures) {np.nanmean([r['seconds_ears'] for r in rs]):.3f}"))
    if lone:
        lines.append("")
        lines.append(f"a lone command (`facefit texture FIT --scan SCAN --out DIR`, {len(lone)} scans): texture step "
                     f"{np.mean([x['texture'] for x in lone]):.3f} s (max {max(x['texture'] for x in lone):.3f}), ears "
                     f"{np.nanmean([x['ears'] for x in lone]):.3f} s (both), wall {np.mean([x['wall'] for x in lone]):.2f} s")
    table = "\n".join(lines) + f"\n\n(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores when it finished)"
    print(table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
