"""`facefit demo --out OUT`: the main job on the embedded default data, results and pictures in OUT.

assets -> generic head picture -> make-db (simulated scans with ground truth) -> register (every
scan fitted) -> summary (catalog counts, timings) and pictures. The stages are driven through their
Python API (synth.make_db.make_db, register.batch.register_database); each is cached, so a second
run skips what is done.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .config import load_config, section
from .errors import FacefitError, check
from .pipeline.cache import atomic_write_json, atomic_write_text, check_writable_folder
from .pipeline.catalog import Catalog, stage_summary
from .pipeline.config import DemoConfig
from .pipeline.layout import DatabaseLayout


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output folder (database in OUT/db, pictures and summary in OUT)")
    p.add_argument("--n", type=int, default=None, help="number of simulated subjects (default: [demo] n_subjects)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: [pipeline] workers, 0 there: every CPU)")
    p.add_argument("--dask-scheduler", metavar="ADDRESS", default=None,
                   help="run the batch stages on a dask.distributed cluster at ADDRESS")
    p.add_argument("--resolution", choices=("full", "low"), default="full",
                   help="scan resolution of the simulated database (low: a small grid, for a quick look)")
    p.add_argument("--scanner", choices=("cylindrical", "structured-light"), default=None,
                   help="simulated scanner (default: [scanner] kind)")


def _note(msg: str) -> None:
    print(f"demo: {msg}", file=sys.stderr, flush=True)


def picture_generic_head(out: Path, size: int) -> Path:
    """OUT/generic_head.png: the generic head from three sides, its feature points drawn when annotated."""
    from .generic import load_generic_head
    from .render import montage, render, save_png

    head = load_generic_head()
    points = None
    try:
        fp = head.points("feature_points")
        points = {k: head.vertices[i] for k, i in fp.items()}
    except FacefitError:
        pass  # not annotated yet in this build
    views = ["front", "three_quarter", "left"]
    images = [render(head.mesh, v, size=(size, size), points=points) for v in views]
    return save_png(out / "generic_head.png", montage(images, titles=[f"generic head: {v}" for v in views]))


def _subject_view_transform(db: Path, scan_id: str, fit_npz: Path | None) -> np.ndarray:
    """4x4 taking scan coordinates to a head-like frame (face towards +z), for pictures only."""
    pose = DatabaseLayout(db).truth_dir(scan_id) / "pose.json"
    if pose.is_file():
        return np.linalg.inv(np.asarray(json.loads(pose.read_text())["scan_from_subject"], np.float64))
    if fit_npz is not None and fit_npz.is_file():
        T = np.load(fit_npz)["scan_from_head"]
        return np.linalg.inv(T)
    return np.eye(4)


def picture_scans_and_fits(db: Path, out: Path, scan_ids: list[str], size: int) -> Path | None:
    """OUT/scans_and_fits.png: per scan, the textured scan, its fitted generic head and the fit textured
    from the scan image through its per-vertex binding (grey: unbound), all in one view."""
    from .io import read_scan
    from .render import montage, render, save_png

    cat = Catalog(db)
    images, titles = [], []
    for sid in scan_ids:
        try:
            scan, _info = read_scan(cat.scan_path(sid))
        except (FacefitError, OSError) as exc:
            _note(f"no picture of {sid}: {exc}")
            continue
        fit_dir = DatabaseLayout(db).fit_dir(sid)
        T = _subject_view_transform(db, sid, fit_dir / "fit.npz")
        scan_h = scan.transformed(T)
        center, extent = scan_h.vertices.mean(0), 1.15 * float(np.ptp(scan_h.vertices, 0).max())
        images.append(render(scan_h, "three_quarter", size=(size, size), center=center, extent=extent))
        titles.append(f"{sid} scan")
        if (fit_dir / "fit.ply").is_file():
            fit, _ = read_scan(fit_dir / "fit.ply", units="mm")
            fit_h = fit.transformed(T).copy(vertex_colors=None, uv=None, texture=None)
            images.append(render(fit_h, "three_quarter", size=(size, size), center=center, extent=extent))
            titles.append(f"{sid} fit")
            # the fit resampled in the generic topology, textured from the scan's image through its binding
            uv = np.load(fit_dir / "fit.npz")["uv"] if (fit_dir / "fit.npz").is_file() else None
            textured = fit_h.copy(uv=uv, texture=scan.texture) if uv is not None and scan.texture is not None else fit_h
            images.append(render(textured, "three_quarter", size=(size, size), center=center, extent=extent,
                                 color=(0.6, 0.6, 0.6)))
            titles.append(f"{sid} fit, scan texture")
        else:
            images += [np.full((size, size, 3), 255, np.uint8)] * 2
            titles += [f"{sid}: no fit", ""]
    if not images:
        return None
    return save_png(out / "scans_and_fits.png", montage(images, columns=6, titles=titles))


def _summary_markdown(summary: dict) -> str:
    lines = ["# facefit demo", "", f"database: `{summary['db']}`, {summary['n_requested']} subjects requested, "
             f"{summary['catalog'].get('scans', 0)} scans in the catalog", "", "| stage | wall s | result |",
             "| --- | --- | --- |"]
    for name, st in summary["stages"].items():
        lines.append(f"| {name} | {st.get('seconds', 0):.1f} | {st.get('note', '')} |")
    lines += ["", "| catalog stage | counts | seconds per item (mean / max) |", "| --- | --- | --- |"]
    for name, st in summary["catalog"].get("stages", {}).items():
        secs = st.get("seconds")
        s = f"{secs['mean']:.2f} / {secs['max']:.2f}" if secs else "-"
        lines.append(f"| {name} | {', '.join(f'{k} {v}' for k, v in sorted(st['counts'].items()))} | {s} |")
        for sid, err in list(st.get("failures", {}).items())[:10]:
            lines.append(f"|  | {sid} failed: {err} | |")
    lines += ["", "pictures: " + ", ".join(f"`{p}`" for p in summary["pictures"])]
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    from .pipeline.executors import default_workers
    from .register.batch import register_database, summary_text
    from .synth.make_db import make_db

    cfg = section(load_config(), "demo", DemoConfig)
    n = cfg.n_subjects if args.n is None else args.n
    check(n >= 1, f"--n {n} is not a positive number of subjects: give 1 or more")
    check(args.workers is None or args.workers >= 1, f"--workers {args.workers}: give 1 or more worker processes")
    out = check_writable_folder(Path(args.out).resolve(), "--out")
    db = DatabaseLayout(out / "db")
    workers = default_workers(args.workers)
    size = cfg.picture_size
    summary = {"db": str(db.root), "n_requested": n, "workers": workers, "stages": {}, "pictures": []}

    def timed(name, fn):
        t0 = time.perf_counter()
        note = fn()
        summary["stages"][name] = {"seconds": time.perf_counter() - t0, "note": note or ""}
        _note(f"{name}: {note or 'done'} ({summary['stages'][name]['seconds']:.1f} s)")

    def assets():
        from .assets import ensure_assets

        return f"MakeHuman CC0 assets in {ensure_assets()}"

    def generic():
        p = picture_generic_head(out, size)
        summary["pictures"].append(p.name)
        return p.name

    def simulate():
        report = make_db(db.root, n, workers=workers, resolution=args.resolution, dask_scheduler=args.dask_scheduler,
                         scanner=args.scanner)
        failed = [r for r in report if "error" in r]
        for r in failed:
            _note(f"make-db: {r['id']}: {r['error']}")
        return f"{len(report) - len(failed)} scans in {db.root}" + (f", {len(failed)} failed" if failed else "")

    def register():
        result = register_database(db.root, workers=workers, dask_scheduler=args.dask_scheduler)
        print(summary_text(result))
        return f"{result.ok + result.cached}/{result.total} scans fitted"

    def pictures():
        ids = [s["scan_id"] for s in Catalog(db.root).scans()][: cfg.n_pictures]
        if not ids:
            return "skipped: no scans"
        p = picture_scans_and_fits(db.root, out, ids, size)
        if p is not None:
            summary["pictures"].append(p.name)
        return p.name if p else "skipped"

    timed("assets", assets)
    timed("generic head", generic)
    timed("make-db", simulate)
    timed("register", register)
    timed("pictures", pictures)
    summary["catalog"] = stage_summary(Catalog(db.root))
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "summary.md", _summary_markdown(summary))
    print(_summary_markdown(summary))
    print(f"demo: results in {out}")
    failed = any(st.get("counts", {}).get("failed") for st in summary["catalog"].get("stages", {}).values())
    return 1 if failed else 0
