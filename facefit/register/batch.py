"""Fit the generic head to every scan of a database (`facefit register DB`, register/register_cmd.py).

Each catalog scan is fitted with facefit.register.fit.fit_scan into DB/fits/<id>/ (the files of
`facefit fit --out`), through the stage runner (pipeline/stage.run_stage) over a process pool or
a Dask cluster. Every outcome is recorded in the catalog (stage "register"); a bad scan is recorded
with its error and never stops the batch. A fit whose artifact key (scan file digests + landmarks +
configuration + facefit version) is already complete is skipped, so an interrupted run resumes, and
two runs on one database share the scans (each is claimed in the catalog while it is fitted).

Workers write the fit and its catalog row themselves (the catalog is safe for several processes),
so on a Dask cluster every worker must see the database folder at the same path (a shared disk).

Only DB/scans/<id>/ is read: a landmarks file beside the scan (a user's own manual points) is used
when present. DB/truth is ground truth for benchmarks and is never read here.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..config import load_config, section
from ..errors import check
from ..pipeline.layout import DatabaseLayout
from ..pipeline.stage import StageJob, StageSummary, run_stage
from .batch_config import METHODS, UNITS, RegisterBatchConfig

if TYPE_CHECKING:
    from .fit import FitResult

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
    named in [register_batch] key_sections, and [texture] when the fit's hair test reads it
    ([register.local] hair_from_colour)."""
    keyed = {k: cfg[k] for k in section(cfg, "register_batch", RegisterBatchConfig).key_sections}
    if cfg["register"]["local"]["hair_from_colour"]:
        keyed["texture"] = cfg["texture"]
    return keyed


def annotation_files() -> list[Path]:
    """The generic head's annotation files (facefit/data/*.json): they shape every fit too."""
    from ..generic import DATA_DIR

    return sorted(DATA_DIR.glob("*.json"))


def fit_metrics(result: FitResult) -> dict:
    """Catalog metrics of a FitResult: bound fraction (all / face), residual (mm) over bound vertices,
    fold-overs, confidence and the time of each step (from its report)."""
    bound = np.asarray(result.bound, bool)
    dist = np.asarray(result.distance, np.float64)
    dist_b = dist[bound & np.isfinite(dist)]
    report = dict(result.report or {})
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


def fit_one(job: StageJob) -> dict:
    """Fit one scan into job.artifact_dir (runs in a worker; the stage runner writes the key and the
    catalog row). job.payload: scan_path, method, units, landmarks_path (or None), cfg. Returns the
    catalog metrics."""
    from ..io import read_landmarks, read_scan
    from ..io.landmarks import landmarks_to_mm
    from ..pipeline.cache import atomic_dir
    from .fit import fit_scan

    task = job.payload
    scan, info = read_scan(task["scan_path"], units=task["units"])
    landmarks = None
    if task["landmarks_path"]:
        points, units = read_landmarks(task["landmarks_path"])
        landmarks = landmarks_to_mm(points, units or info["units"])  # no units: the scan file's own
    cfg = _one_query_thread(task["cfg"]) if task.get("pooled") else task["cfg"]
    result = fit_scan(scan, landmarks=landmarks, cfg=cfg, method=task["method"])
    with atomic_dir(job.artifact_dir) as tmp:
        result.save(tmp, units=info["units"])
    metrics = fit_metrics(result)
    metrics["landmarks"] = "file" if landmarks is not None else "automatic"
    metrics["units"] = info["units"]
    return metrics


def _one_query_thread(cfg: dict) -> dict:
    """cfg with [register.rigid] query_workers = 1: a pool's processes already take every core (the
    fits are the same with any number of query threads)."""
    register = dict(cfg.get("register", {}))
    register["rigid"] = {**register.get("rigid", {}), "query_workers": 1}
    return {**cfg, "register": register}


def plan_jobs(db_dir: str | Path, cfg: dict, method: str = "facefit", scan_ids: list[str] | None = None,
              units: str = "auto") -> list[StageJob]:
    """One StageJob per catalog scan (all of them, or those in scan_ids), its key from the scan's
    files, the landmarks file beside it, the annotation files, the configuration and the method."""
    from ..pipeline.cache import artifact_key
    from ..pipeline.catalog import Catalog

    layout = DatabaseLayout(db_dir)
    check(layout.root.is_dir(), f"database folder {layout.root} not found: give a folder made by `facefit make-db` "
                                "or one with a catalog.sqlite")
    check(layout.is_database(),
          f"{layout.root} has no {layout.catalog.name}: make the database with `facefit make-db` or add scans to its catalog")
    bcfg = section(cfg, "register_batch", RegisterBatchConfig)
    scans = Catalog(layout.root).scans()
    if scan_ids:
        known = {s["scan_id"] for s in scans}
        missing = sorted(set(scan_ids) - known)
        check(not missing, f"scan ids {missing[:5]} are not in the catalog of {layout.root}: give ids from it")
        scans = [s for s in scans if s["scan_id"] in set(scan_ids)]
    key_config = {"fit": fit_config(cfg), "method": method, "units": units}
    annotations = annotation_files()
    jobs = []
    for s in scans:
        scan_path = layout.root / s["path"]
        lm = scan_landmarks_file(scan_path, list(bcfg.landmark_files)) if scan_path.is_file() else None
        # a missing scan file gets a key of its own and fails in the worker, recorded as an error
        inputs = [*scan_input_files(scan_path), lm or "no-landmarks"] if scan_path.is_file() else [f"missing {scan_path}"]
        payload = {"scan_path": str(scan_path), "method": method, "units": units,
                   "landmarks_path": str(lm) if lm else None, "cfg": cfg}
        jobs.append(StageJob(s["scan_id"], layout.fit_dir(s["scan_id"]),
                             artifact_key(STAGE, [*inputs, *annotations], key_config), payload))
    return jobs


def register_database(db_dir: str | Path, workers: int | None = None, dask_scheduler: str | None = None,
                      force: bool = False, method: str = "facefit", cfg: dict | None = None,
                      scan_ids: list[str] | None = None, units: str = "auto") -> StageSummary:
    """Fit every catalog scan of db_dir (or those in scan_ids) into db_dir/fits/<id>/, through the
    stage runner (skip complete fits, claim, record in the catalog). workers: processes (default
    [register_batch] workers). Returns the StageSummary (one record per scan, in catalog order)."""
    from ..pipeline.catalog import Catalog

    check(method in METHODS, f"unknown method '{method}': use one of {', '.join(METHODS)}")
    check(units in UNITS, f"unknown units '{units}': use one of {', '.join(UNITS)}")
    cfg = cfg or load_config()
    if workers is None:
        workers = section(cfg, "register_batch", RegisterBatchConfig).workers
    check(isinstance(workers, int) and workers >= 1, f"--workers {workers} is not a positive number: give 1 or more")
    jobs = plan_jobs(db_dir, cfg, method=method, scan_ids=scan_ids, units=units)
    for job in jobs:  # not in the key: the fits are the same either way
        job.payload["pooled"] = workers > 1
    return run_stage(STAGE, Catalog(db_dir), jobs, fit_one, workers=workers, dask_scheduler=dask_scheduler,
                     force=force)


def summary_text(summary: StageSummary) -> str:
    """A short human-readable account of register_database's summary."""
    recs = summary.records
    lines = [f"register: {summary.total} scans: {summary.ok} fitted, {summary.cached} already done (cached), "
             f"{summary.failed} failed" + (f", {summary.skipped} being fitted by another run" if summary.skipped else "")]
    ok = [r for r in recs if r.status == "ok" and r.metrics]
    if ok:
        secs = [r.seconds for r in ok]
        bound = [r.metrics["bound_fraction"] for r in ok]
        resid = [r.metrics["residual_median_mm"] for r in ok if r.metrics["residual_median_mm"] is not None]
        lines.append(f"  fit time {np.mean(secs):.1f} s a scan (max {np.max(secs):.1f} s); "
                     f"bound fraction {np.mean(bound):.3f} mean, {np.min(bound):.3f} min"
                     + (f"; residual median {np.median(resid):.2f} mm" if resid else ""))
    for r in recs:
        if r.status == "failed":
            lines.append(f"  {r.scan_id}: {r.error}")
    return "\n".join(lines)
