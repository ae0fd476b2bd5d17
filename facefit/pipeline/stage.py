"""The one stage runner: a list of jobs in, one record per job out, every outcome in the catalog.

A per-scan batch stage (make-db, register, and the coming build-model or texture stages) is

    jobs = [StageJob(scan_id, artifact_dir, key, payload), ...]     # keys from cache.artifact_key
    summary = run_stage("texture", Catalog(db), jobs, make_texture, workers=2)

where `make_texture(job) -> dict | None` is a module-level function that writes the artifact folder
job.artifact_dir (best through cache.atomic_dir; also the folders in job.also, if any) and returns
metrics for the catalog. For every job the runner

1. skips it when every artifact folder already holds its key (recorded 'cached', with the metrics of
   the attempt that made it);
2. else claims the scan in the catalog (Catalog.claim), so that two runs on one database share the
   work: a scan another live run holds is recorded 'skipped'; a claim left by a killed run is taken
   over, and the killed run's temporary folders beside the artifact are removed;
3. runs `fn(job)` (in this process, a process pool, or on Dask: executors.run_batch), then writes the
   key into each artifact folder (last: a crash leaves the job to redo), and records 'ok' with the
   seconds and metrics, or 'failed' with the error's message. The record is written by the worker at
   once, so the catalog shows progress and a killed batch loses nothing; a rerun resumes.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Callable

from ..errors import FacefitError
from .cache import is_complete, mark_complete, remove_temporaries, stale_temporaries
from .catalog import Catalog
from .executors import error_message, run_batch


@dataclass(frozen=True)
class StageJob:
    """One item of a stage: the scan it is about, where its artifact goes, its key, what fn receives.

    also: further folders that belong to the same artifact (make-db: the scan's truth folder); the
    job is complete when all of them hold the key.
    """

    scan_id: str
    artifact_dir: Path
    key: str
    payload: Any = None
    also: tuple[Path, ...] = ()

    @property
    def folders(self) -> tuple[Path, ...]:
        return (*(Path(p) for p in self.also), Path(self.artifact_dir))

    def is_complete(self) -> bool:
        return all(is_complete(p, self.key) for p in self.folders)


@dataclass(frozen=True)
class StageRecord:
    """The outcome of one job: status 'ok' | 'cached' | 'failed' | 'skipped' (another run holds it)."""

    scan_id: str
    status: str
    seconds: float | None
    error: str | None
    metrics: dict
    key: str
    artifact: Path


@dataclass
class StageSummary:
    """What run_stage did: the records in job order, and their counts."""

    stage: str
    records: list[StageRecord] = field(default_factory=list)
    wall_seconds: float = 0.0

    def _count(self, status: str) -> int:
        return sum(r.status == status for r in self.records)

    @property
    def total(self) -> int:
        return len(self.records)

    @property
    def ok(self) -> int:
        return self._count("ok")

    @property
    def cached(self) -> int:
        return self._count("cached")

    @property
    def failed(self) -> int:
        return self._count("failed")

    @property
    def skipped(self) -> int:
        return self._count("skipped")

    @property
    def seconds(self) -> float:
        """Sum of the seconds of the jobs that ran."""
        return float(sum(r.seconds or 0.0 for r in self.records if r.status == "ok"))

    @property
    def errors(self) -> dict[str, str]:
        return {r.scan_id: r.error for r in self.records if r.status in ("failed", "skipped")}

    def line(self) -> str:
        busy = f", {self.skipped} taken by another run" if self.skipped else ""
        return (f"{self.stage}: {self.total} items, {self.ok} ok, {self.cached} cached, {self.failed} failed"
                f"{busy} in {self.wall_seconds:.1f} s")


def _relative(catalog: Catalog, path: Path) -> str:
    try:
        return Path(path).absolute().relative_to(catalog.db_dir).as_posix()
    except ValueError:
        return str(path)


def _run_job(stage: str, catalog: Catalog, fn: Callable, force: bool, stale_s: float, job: StageJob) -> dict:
    """Claim, run, mark and record one job (in the worker). Returns the record's fields."""
    t0 = time.perf_counter()
    artifact = _relative(catalog, job.artifact_dir)
    claim = catalog.claim(stage, job.scan_id, stale_s=stale_s)
    if claim is not None:  # another live run holds it: it will record the outcome
        error = f"another run (pid {claim['pid']} on {claim['host']}) is working on it"
        catalog.record(stage, job.scan_id, "skipped", key=job.key, error=error)
        return {"status": "skipped", "seconds": None, "metrics": {}, "error": error}
    try:
        if not force and job.is_complete():  # another run finished it meanwhile
            catalog.record(stage, job.scan_id, "cached", key=job.key, seconds=0.0, artifact=artifact)
            return {"status": "cached", "seconds": 0.0, "metrics": {}, "error": None}
        for folder in job.folders:  # a killed run's half-written folders: we hold the claim, nobody writes them
            remove_temporaries(folder)
        try:
            metrics = fn(job) or {}
            for folder in job.folders:  # the keys go in last, and only once fn has returned
                mark_complete(folder, job.key)
            out = {"status": "ok", "seconds": time.perf_counter() - t0, "metrics": metrics, "error": None}
        except Exception as exc:  # noqa: BLE001 - one bad item must not stop the stage
            out = {"status": "failed", "seconds": time.perf_counter() - t0, "metrics": {}, "error": error_message(exc)}
        catalog.record(stage, job.scan_id, out["status"], key=job.key, seconds=out["seconds"], error=out["error"],
                       artifact=artifact if out["status"] == "ok" else None, metrics=out["metrics"])
        return out
    finally:
        catalog.release(stage, job.scan_id)


def run_stage(stage: str, catalog: Catalog, jobs: list[StageJob], fn: Callable[[StageJob], dict | None],
              workers: int = 1, dask_scheduler: str | None = None, force: bool = False,
              stale_s: float | None = None) -> StageSummary:
    """Run `fn` over the jobs that are not complete; record every job in `catalog`.

    workers: processes (1: this one); dask_scheduler: a dask.distributed address instead.
    force: run every job even when its artifact is complete.
    stale_s: a claim from another machine older than this is taken over (default [pipeline] claim_stale_s).
    Returns a StageSummary whose records are in job order.
    """
    if not isinstance(catalog, Catalog):
        raise FacefitError("run_stage needs a Catalog: open one with Catalog(db_dir)")
    ids = [j.scan_id for j in jobs]
    if len(set(ids)) != len(ids):
        raise FacefitError(f"stage {stage} got the same scan id twice: give each job its own scan_id")
    if stale_s is None:
        from ..config import load_config, section
        from .config import PipelineConfig

        stale_s = section(load_config(), "pipeline", PipelineConfig).claim_stale_s
    t0 = time.perf_counter()
    _sweep_stale(stage, jobs)
    records: dict[str, StageRecord] = {}
    todo = []
    made_by = None
    for job in jobs:
        if not force and job.is_complete():
            if made_by is None:  # a cached job is logged with the metrics of the attempt that made it
                made_by = {(r["scan_id"], r["key"]): r["metrics"] for r in catalog.results(stage, status="ok")}
            metrics = made_by.get((job.scan_id, job.key), {})
            catalog.record(stage, job.scan_id, "cached", key=job.key, seconds=0.0,
                           artifact=_relative(catalog, job.artifact_dir), metrics=metrics)
            records[job.scan_id] = StageRecord(job.scan_id, "cached", 0.0, None, metrics, job.key,
                                               Path(job.artifact_dir))
        else:
            todo.append(job)
    task = partial(_run_job, stage, catalog, fn, force, float(stale_s))
    for job, res, err in run_batch(task, todo, workers=workers, dask_scheduler=dask_scheduler, desc=stage):
        if res is None:  # the wrapper itself failed (worker lost, unpicklable payload): nothing was recorded
            res = {"status": "failed", "seconds": None, "metrics": {}, "error": err or "unknown failure"}
            catalog.record(stage, job.scan_id, "failed", key=job.key, error=res["error"])
            catalog.release(stage, job.scan_id, any_owner=True)
        records[job.scan_id] = StageRecord(job.scan_id, res["status"], res["seconds"], res["error"],
                                           res["metrics"] or {}, job.key, Path(job.artifact_dir))
    return StageSummary(stage, [records[j.scan_id] for j in jobs], time.perf_counter() - t0)


def _sweep_stale(stage: str, jobs: list[StageJob]) -> None:
    """Remove the temporary files and folders that killed runs left beside the artifacts (their
    process is gone from this machine), and say so."""
    parents = {Path(f).parent for j in jobs for f in j.folders}
    stale = [p for parent in sorted(parents) for p in stale_temporaries(parent)]
    for p in stale:
        remove_temporaries(p.parent, only=p)
    if stale:
        print(f"{stage}: removed {len(stale)} temporary file(s) or folder(s) left by a killed run "
              f"(e.g. {stale[0]})", file=sys.stderr)

