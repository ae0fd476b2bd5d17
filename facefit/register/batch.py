"""`facefit register DB`: fit the generic head to every scan of a database.

Each catalog scan is fitted with facefit.register.fit.fit_scan into DB/fits/<id>/ (the files of
`facefit fit --out`), over a process pool or a Dask cluster. Every outcome is recorded in the
catalog (stage "register"); a bad scan is recorded with its error and never stops the batch. A fit
whose artifact key (scan file digests + landmarks + configuration + facefit version) is already
complete is skipped, so an interrupted run resumes.

Workers write the fit and its catalog row themselves (the catalog is safe for several processes),
so on a Dask cluster every worker must see the database folder at the same path (a shared disk).

Only DB/scans/<id>/ is read: a landmarks file beside the scan (a user's own manual points) is used
when present. DB/truth is ground truth for benchmarks and is never read here.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from ..config import load_config
from ..errors import FacefitError, check

STAGE = "register"


# ------------------------------------------------------------------------------------------
# pieces
def scan_landmarks_file(scan_path: str | Path, names: list[str]) -> Path | None:
    """The landmarks file beside a scan (first of `names` that exists), or None."""
    folder = Path(scan_path).parent
    for name in names:
        p = folder / name
        if p.is_file():
            return p
    return None


def scan_input_files(scan_path: str | Path) -> list[Path]:
    """The scan file and its companions with the same stem (.mtl, texture images), sorted."""
    scan_path = Path(scan_path)
    companions = [p for p in scan_path.parent.glob(scan_path.stem + ".*")
                  if p != scan_path and p.suffix.lower() in (".mtl", ".png", ".jpg", ".jpeg", ".bmp", ".tif")]
    return [scan_path] + sorted(companions)


def fit_config(cfg: dict) -> dict:
    """The part of the configuration that determines a fit (for the artifact key): the sections
    named in [register_batch] key_sections."""
    return {k: cfg.get(k) for k in cfg["register_batch"]["key_sections"]}


def annotation_files() -> list[Path]:
    """The generic head's annotation files (facefit/data/*.json): they shape every fit too."""
    from ..generic import DATA_DIR

    return sorted(DATA_DIR.glob("*.json"))


def fit_metrics(result) -> dict:
    """Catalog metrics of a FitResult: bound fraction (all / face), residual (mm) over bound vertices,
    fold-overs, confidence and the time of each step (from its report)."""
    bound = np.asarray(result.bound, bool)
    dist = np.asarray(result.distance, np.float64)
    dist_b = dist[bound & np.isfinite(dist)]
    report = dict(getattr(result, "report", None) or {})
    metrics = {
        "n_vertices": int(len(bound)),
        "bound_fraction": float(bound.mean()) if len(bound) else 0.0,
        "residual_median_mm": float(np.median(dist_b)) if len(dist_b) else None,
        "residual_p95_mm": float(np.percentile(dist_b, 95)) if len(dist_b) else None,
    }
    for name in ("face_bound_fraction", "foldovers", "method", "scale"):
        if isinstance(report.get(name), (int, float, str)):
            metrics[name] = report[name]
    conf = report.get("confidence")
    if isinstance(conf, dict):
        metrics["confidence"] = conf.get("value")
        metrics["confidence_level"] = conf.get("level")
        metrics["confidence_reasons"] = list(conf.get("reasons") or [])
    elif isinstance(conf, (int, float)):
        metrics["confidence"] = float(conf)
    seconds = report.get("seconds")
    if isinstance(seconds, dict):
        metrics["step_seconds"] = {k: float(v) for k, v in seconds.items() if isinstance(v, (int, float))}
    return metrics


def fit_one(task: dict) -> dict:
    """Fit one scan (runs in a worker process). task: scan_id, scan_path, out_dir, key, method,
    units, landmarks_path (or None), cfg. Returns {"status", "seconds", "error", "metrics"}; an
    error in the fit is returned, not raised, so that the time spent is recorded too."""
    from ..io import UNIT_SCALE_MM, read_scan
    from ..pipeline.cache import atomic_dir, mark_complete
    from ..pipeline.executors import error_message
    from .fit import fit_scan

    t0 = time.perf_counter()
    try:
        scan, info = read_scan(task["scan_path"], units=task.get("units", "auto"))
        landmarks = None
        if task.get("landmarks_path"):
            from ..io import read_landmarks

            points, units = read_landmarks(task["landmarks_path"])
            # a file without units is in the scan file's own coordinates
            to_mm = UNIT_SCALE_MM[units] if units else float(info.get("scale_to_mm", 1.0))
            landmarks = {k: np.asarray(v, np.float64) * to_mm for k, v in points.items()}
        result = fit_scan(scan, landmarks=landmarks, cfg=task["cfg"], method=task["method"])
        out_dir = Path(task["out_dir"])
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        with atomic_dir(out_dir) as tmp:
            result.save(tmp, units=info.get("units", "mm"))
            mark_complete(tmp, task["key"])  # written last: a fit without it is incomplete
        metrics = fit_metrics(result)
        metrics["landmarks"] = "file" if landmarks is not None else "automatic"
        metrics["units"] = info.get("units", "mm")
        out = {"status": "ok", "seconds": time.perf_counter() - t0, "error": None, "metrics": metrics}
    except Exception as exc:  # one bad scan must not stop the batch
        out = {"status": "failed", "seconds": time.perf_counter() - t0, "error": error_message(exc), "metrics": None}
    record_outcome(task, out)  # at once, so the catalog shows progress and an interrupted batch loses nothing
    return out


def record_outcome(task: dict, out: dict) -> None:
    """Log one fit's outcome in the catalog of task["db"] (stage "register")."""
    from ..pipeline.catalog import Catalog

    ok = out["status"] == "ok"
    Catalog(task["db"]).record(STAGE, task["scan_id"], out["status"], key=task["key"] if ok else None,
                               seconds=out["seconds"], error=out["error"], artifact=task["artifact"] if ok else None,
                               metrics=out["metrics"])


def plan_tasks(db_dir: str | Path, cfg: dict, method: str = "facefit", force: bool = False,
               scan_ids: list[str] | None = None, units: str = "auto") -> tuple[list[dict], list[dict]]:
    """(todo, done): one task per catalog scan; `done` holds those whose fit is already complete."""
    from ..pipeline.cache import artifact_key, is_complete
    from ..pipeline.catalog import Catalog

    db_dir = Path(db_dir)
    check(db_dir.is_dir(), f"database folder {db_dir} not found: give a folder made by `facefit make-db` "
                           "or one with a catalog.sqlite")
    check((db_dir / "catalog.sqlite").is_file(),
          f"{db_dir} has no catalog.sqlite: make the database with `facefit make-db` or add scans to its catalog")
    bcfg = cfg["register_batch"]
    scans = Catalog(db_dir).scans()
    if scan_ids:
        known = {s["scan_id"] for s in scans}
        missing = sorted(set(scan_ids) - known)
        check(not missing, f"scan ids {missing[:5]} are not in the catalog of {db_dir}: give ids from it")
        scans = [s for s in scans if s["scan_id"] in set(scan_ids)]
    key_config = {"fit": fit_config(cfg), "method": method, "units": units}
    annotations = annotation_files()
    todo, done = [], []
    for s in scans:
        scan_path = db_dir / s["path"]
        out_dir = db_dir / bcfg["fits_folder"] / s["scan_id"]
        task = {"db": str(db_dir), "scan_id": s["scan_id"], "scan_path": str(scan_path), "out_dir": str(out_dir),
                "artifact": str(out_dir.relative_to(db_dir)), "method": method, "units": units, "cfg": cfg,
                "landmarks_path": None, "key": None}
        if scan_path.is_file():
            lm = scan_landmarks_file(scan_path, bcfg["landmark_files"])
            task["landmarks_path"] = str(lm) if lm else None
            inputs = [*scan_input_files(scan_path), lm if lm else "no-landmarks", *annotations]
            task["key"] = artifact_key(STAGE, inputs, key_config)
            if not force and is_complete(out_dir, task["key"]):
                done.append(task)
                continue
        todo.append(task)  # a missing scan file fails in the worker and is recorded as an error
    return todo, done


def register_database(db_dir: str | Path, workers: int | None = None, dask_scheduler: str | None = None,
                      force: bool = False, method: str = "facefit", cfg: dict | None = None,
                      scan_ids: list[str] | None = None, units: str = "auto") -> list[dict]:
    """Fit every catalog scan of db_dir into db_dir/fits/<id>/ and record it in the catalog.

    Returns one row per scan: scan_id, status ('ok' | 'failed' | 'cached'), seconds, error, metrics, artifact.
    """
    from ..pipeline.catalog import Catalog
    from ..pipeline.executors import run_batch

    check(method in ("facefit", "paper"), f"unknown method '{method}': use 'facefit' or 'paper'")
    cfg = cfg or load_config()
    workers = int(workers or cfg["register_batch"]["workers"])
    check(workers >= 1, f"--workers {workers} is not a positive number: give 1 or more")
    db_dir = Path(db_dir)
    todo, done = plan_tasks(db_dir, cfg, method=method, force=force, scan_ids=scan_ids, units=units)
    catalog = Catalog(db_dir)
    rows = []
    # a skipped fit is logged as 'cached', with the metrics of the attempt that made it
    made_by = {(r["scan_id"], r["key"]): r["metrics"] for r in catalog.results(STAGE, status="ok")} if done else {}
    for task in done:
        metrics = made_by.get((task["scan_id"], task["key"])) or _metrics_from_artifact(task["out_dir"])
        catalog.record(STAGE, task["scan_id"], "cached", key=task["key"], seconds=0.0, artifact=task["artifact"],
                       metrics=metrics)
        rows.append({"scan_id": task["scan_id"], "status": "cached", "seconds": 0.0, "error": None,
                     "metrics": metrics, "artifact": task["artifact"]})
    if todo:
        results = run_batch(fit_one, todo, workers=workers, dask_scheduler=dask_scheduler, desc="register")
        for task, out, err in results:
            if out is None:  # the worker itself died (or the executor lost the item): fit_one recorded nothing
                out = {"status": "failed", "seconds": None, "error": err or "unknown failure", "metrics": None}
                record_outcome(task, out)
            rows.append({"scan_id": task["scan_id"], **out,
                         "artifact": task["artifact"] if out["status"] == "ok" else None})
    order = {t["scan_id"]: i for i, t in enumerate(sorted(todo + done, key=lambda t: t["scan_id"]))}
    return sorted(rows, key=lambda r: order[r["scan_id"]])


def _metrics_from_artifact(out_dir: str | Path) -> dict | None:
    from .fit import FitResult

    try:
        return fit_metrics(FitResult.load(out_dir))
    except Exception:  # a metrics summary is a convenience; the fit itself is complete
        return None


def summary_text(rows: list[dict]) -> str:
    """A short human-readable summary of register_database's rows."""
    n = {s: sum(r["status"] == s for r in rows) for s in ("ok", "cached", "failed")}
    lines = [f"register: {len(rows)} scans: {n['ok']} fitted, {n['cached']} already done (cached), {n['failed']} failed"]
    ok = [r for r in rows if r["status"] == "ok" and r["metrics"]]
    if ok:
        secs = [r["seconds"] for r in ok]
        bound = [r["metrics"]["bound_fraction"] for r in ok]
        resid = [r["metrics"]["residual_median_mm"] for r in ok if r["metrics"]["residual_median_mm"] is not None]
        lines.append(f"  fit time {np.mean(secs):.1f} s a scan (max {np.max(secs):.1f} s); "
                     f"bound fraction {np.mean(bound):.3f} mean, {np.min(bound):.3f} min"
                     + (f"; residual median {np.median(resid):.2f} mm" if resid else ""))
    for r in rows:
        if r["status"] == "failed":
            lines.append(f"  {r['scan_id']}: {r['error']}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------
# command line
def add_arguments(parser) -> None:
    parser.add_argument("db", help="database folder (with catalog.sqlite and scans/)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes (default: [register_batch] workers in the config)")
    parser.add_argument("--dask-scheduler", metavar="ADDRESS", default=None,
                        help="run on a dask.distributed cluster at ADDRESS (e.g. tcp://host:8786) instead")
    parser.add_argument("--force", action="store_true", help="refit scans whose fit is already complete")
    parser.add_argument("--method", choices=["facefit", "paper"], default="facefit",
                        help="facefit (default) or the paper's RBF + closest point")
    parser.add_argument("--units", choices=["auto", "mm", "cm", "m"], default="auto", help="scan file units")
    parser.add_argument("--scan", dest="scan_ids", action="append", metavar="ID",
                        help="fit only this scan id (repeatable)")


def run(args) -> int:
    rows = register_database(args.db, workers=args.workers, dask_scheduler=args.dask_scheduler, force=args.force,
                             method=args.method, scan_ids=args.scan_ids, units=args.units)
    print(summary_text(rows))
    if not rows:
        print("register: the catalog has no scans: add scans with `facefit make-db`", file=sys.stderr)
    # a failed scan is recorded, not fatal: exit 1 so scripts notice, 0 when all fitted
    return 1 if any(r["status"] == "failed" for r in rows) else 0


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(prog="facefit register")
    add_arguments(p)
    try:
        sys.exit(run(p.parse_args()))
    except FacefitError as exc:
        print(f"facefit register: error: {exc}", file=sys.stderr)
        sys.exit(exc.exit_code)
