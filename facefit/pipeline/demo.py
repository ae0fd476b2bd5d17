"""`facefit demo --out OUT`: the main job on the embedded default data, results and pictures in OUT.

assets -> generic head picture -> make-db (simulated scans with ground truth) -> register (every
scan fitted) -> summary (catalog counts, timings) and pictures. Each stage is cached, so a second
run skips what is done. A stage whose module is not in this build is skipped with a note.
"""
from __future__ import annotations

import importlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from ..config import load_config
from ..errors import FacefitError, check
from .cache import atomic_write_json, atomic_write_text


def add_arguments(p) -> None:
    p.add_argument("--out", required=True, help="output folder (database in OUT/db, pictures and summary in OUT)")
    p.add_argument("--n", type=int, default=None, help="number of simulated subjects (default: [demo] n_subjects)")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: every CPU)")
    p.add_argument("--dask-scheduler", metavar="ADDRESS", default=None,
                   help="run the batch stages on a dask.distributed cluster at ADDRESS")
    p.add_argument("--make-db-args", default="", metavar="'ARGS'",
                   help="extra arguments passed to `facefit make-db` (quoted), e.g. '--resolution 0.5'")


def _note(msg: str) -> None:
    print(f"demo: {msg}", file=sys.stderr, flush=True)


def _module(name: str):
    """The module, or None when this build does not have it (its own import errors propagate)."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name == name:
            return None
        raise


def _make_db_argv(db: Path, n: int, extra: list[str]) -> list[str]:
    """The `facefit make-db` arguments for database folder `db`, whatever spelling its parser uses."""
    from ..cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices["make-db"]
    options = {s for a in sub._actions for s in a.option_strings}
    positional = [a for a in sub._actions if not a.option_strings and a.dest != "help"]
    argv = ["make-db"]
    if positional:
        argv.append(str(db))
    else:
        flag = next((f for f in ("--out", "--db", "--db-dir") if f in options), None)
        check(flag is not None, "facefit make-db takes no database folder argument: update facefit.pipeline.demo")
        argv += [flag, str(db)]
    argv += ["--n", str(n)] + extra
    return argv


def picture_generic_head(out: Path, size: int) -> Path:
    """OUT/generic_head.png: the generic head from three sides, its feature points drawn when annotated."""
    from ..generic import load_generic_head
    from ..render import montage, render, save_png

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
    pose = db / "truth" / scan_id / "pose.json"
    if pose.is_file():
        return np.linalg.inv(np.asarray(json.loads(pose.read_text())["scan_from_subject"], np.float64))
    if fit_npz is not None and fit_npz.is_file():
        T = np.load(fit_npz)["scan_from_head"]
        return np.linalg.inv(T)
    return np.eye(4)


def picture_scans_and_fits(db: Path, out: Path, scan_ids: list[str], size: int) -> Path | None:
    """OUT/scans_and_fits.png: per scan, the textured scan, its fitted generic head and the fit textured
    from the scan image through its per-vertex binding (grey: unbound), all in one view."""
    io = _module("facefit.io")
    if io is None or not hasattr(io, "read_scan"):
        _note("facefit.io is not in this build: no scan pictures")
        return None
    from ..pipeline.catalog import Catalog
    from ..render import montage, render, save_png

    cat = Catalog(db)
    images, titles = [], []
    for sid in scan_ids:
        try:
            scan, _info = io.read_scan(cat.scan_path(sid))
        except (FacefitError, OSError) as exc:
            _note(f"no picture of {sid}: {exc}")
            continue
        fit_dir = db / "fits" / sid
        T = _subject_view_transform(db, sid, fit_dir / "fit.npz")
        scan_h = scan.transformed(T)
        center, extent = scan_h.vertices.mean(0), 1.15 * float(np.ptp(scan_h.vertices, 0).max())
        images.append(render(scan_h, "three_quarter", size=(size, size), center=center, extent=extent))
        titles.append(f"{sid} scan")
        if (fit_dir / "fit.ply").is_file():
            fit, _ = io.read_scan(fit_dir / "fit.ply", units="mm")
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


def stage_summary(db: Path) -> dict:
    """{stage: {counts, seconds mean/median/max over 'ok' rows}} from the catalog of db."""
    from .catalog import Catalog

    cat = Catalog(db)
    out = {"scans": len(cat.scans()), "stages": {}}
    for stage in cat.stages():
        rows = cat.results(stage, latest_only=True)
        ok_secs = [r["seconds"] for r in cat.results(stage, "ok") if r["seconds"] is not None]
        entry = {"counts": cat.counts(stage)}
        if ok_secs:
            entry["seconds"] = {"mean": float(np.mean(ok_secs)), "median": float(np.median(ok_secs)),
                                "max": float(np.max(ok_secs)), "n": len(ok_secs)}
        failures = {r["scan_id"]: r["error"] for r in rows if r["status"] == "failed"}
        if failures:
            entry["failures"] = failures
        out["stages"][stage] = entry
    return out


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


def run(args) -> int:
    import shlex

    from ..cli import main as cli_main
    from .executors import default_workers

    cfg = load_config()["demo"]
    n = cfg["n_subjects"] if args.n is None else args.n
    check(n >= 1, f"--n {n} is not a positive number of subjects: give 1 or more")
    out = Path(args.out).resolve()
    check(not out.is_file(), f"--out {out} is a file: give a folder")
    out.mkdir(parents=True, exist_ok=True)
    db = out / "db"
    workers = default_workers(args.workers)
    size = int(cfg["picture_size"])
    summary = {"db": str(db), "n_requested": n, "workers": workers, "stages": {}, "pictures": []}

    def timed(name, fn):
        t0 = time.perf_counter()
        note = fn()
        summary["stages"][name] = {"seconds": time.perf_counter() - t0, "note": note or ""}
        _note(f"{name}: {note or 'done'} ({summary['stages'][name]['seconds']:.1f} s)")

    def assets():
        from ..assets import ensure_assets

        return f"MakeHuman CC0 assets in {ensure_assets()}"

    def generic():
        p = picture_generic_head(out, size)
        summary["pictures"].append(p.name)
        return p.name

    def make_db():
        if _module("facefit.synth.make_db") is None:
            return "skipped: facefit.synth.make_db is not in this build"
        argv = _make_db_argv(db, n, shlex.split(args.make_db_args))
        if "--workers" in _make_db_options():
            argv += ["--workers", str(workers)]
        rc = cli_main(argv)
        if rc != 0:
            raise FacefitError(f"make-db exited with status {rc}: see its messages above")
        return f"{len(_scan_ids(db))} scans in {db}"

    def register():
        batch = _module("facefit.register.batch")
        if batch is None or _module("facefit.register.fit") is None:
            return "skipped: facefit.register (batch and fit) is not in this build"
        if not (db / "catalog.sqlite").is_file():
            return "skipped: no database"
        rows = batch.register_database(db, workers=workers, dask_scheduler=args.dask_scheduler)
        print(batch.summary_text(rows))
        n_ok = sum(r["status"] in ("ok", "cached") for r in rows)
        return f"{n_ok}/{len(rows)} scans fitted"

    def pictures():
        ids = _scan_ids(db)[: int(cfg["n_pictures"])]
        if not ids:
            return "skipped: no scans"
        p = picture_scans_and_fits(db, out, ids, size)
        if p is not None:
            summary["pictures"].append(p.name)
        return p.name if p else "skipped"

    timed("assets", assets)
    timed("generic head", generic)
    timed("make-db", make_db)
    timed("register", register)
    timed("pictures", pictures)
    summary["catalog"] = stage_summary(db) if (db / "catalog.sqlite").is_file() else {}
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "summary.md", _summary_markdown(summary))
    print(_summary_markdown(summary))
    print(f"demo: results in {out}")
    failed = any(st.get("counts", {}).get("failed") for st in summary["catalog"].get("stages", {}).values())
    return 1 if failed else 0


def _make_db_options() -> set[str]:
    from ..cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["make-db"]
    return {s for a in sub._actions for s in a.option_strings}


def _scan_ids(db: Path) -> list[str]:
    if not (db / "catalog.sqlite").is_file():
        return []
    from .catalog import Catalog

    return [s["scan_id"] for s in Catalog(db).scans()]
