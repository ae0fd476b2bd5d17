"""A stage over a database: skip what is cached, run the rest in a batch, log everything in the catalog.

A stage is a module-level function `fn(job: StageJob) -> dict | None` that writes one artifact folder
(use cache.atomic_dir) and returns metrics. `run_stage` gives it a list of StageJob: the jobs whose
artifact folder already holds their key are recorded 'cached' and not run; the others run through
executors.run_batch, their `.key` is written after `fn` returns, and each is recorded 'ok' or
'failed' with its wall-clock seconds and error message. A rerun therefore resumes where it stopped.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from ..errors import FacefitError
from .cache import is_complete, mark_complete
from .catalog import Catalog
from .executors import error_message, run_batch


@dataclass
class StageJob:
    """One item of a stage: the scan it is about, where its artifact goes, its key, what fn receives."""

    scan_id: str
    artifact_dir: Path
    key: str
    payload: Any = None


@dataclass
class StageSummary:
    stage: str
    total: int = 0
    ok: int = 0
    failed: int = 0
    cached: int = 0
    seconds: float = 0.0          # sum of per-item seconds of the items that ran
    wall_seconds: float = 0.0
    errors: dict[str, str] = field(default_factory=dict)

    def line(self) -> str:
        return (f"{self.stage}: {self.total} items, {self.ok} ok, {self.cached} cached, {self.failed} failed "
                f"in {self.wall_seconds:.1f} s")


def _run_job(fn: Callable, job: StageJob) -> dict:
    t0 = time.perf_counter()
    try:
        metrics = fn(job)
        # the key goes in last, and only once fn has returned: a crash leaves the item to redo
        mark_complete(job.artifact_dir, job.key)
        return {"status": "ok", "seconds": time.perf_counter() - t0, "metrics": metrics or {}, "error": None}
    except Exception as exc:  # noqa: BLE001 - one bad item must not stop the stage
        return {"status": "failed", "seconds": time.perf_counter() - t0, "metrics": {}, "error": error_message(exc)}


def run_stage(stage: str, catalog: Catalog, jobs: list[StageJob], fn: Callable, workers: int = 1,
              dask_scheduler: str | None = None, force: bool = False) -> StageSummary:
    """Run `fn` over the jobs not already complete; record every job in `catalog`. Returns a summary.

    force: run every job even when its artifact is complete.
    """
    from functools import partial

    if not isinstance(catalog, Catalog):
        raise FacefitError("run_stage needs a Catalog: open one with Catalog(db_dir)")
    ids = [j.scan_id for j in jobs]
    if len(set(ids)) != len(ids):
        raise FacefitError(f"stage {stage} got the same scan id twice: give each job its own scan_id")
    t0 = time.perf_counter()
    summary = StageSummary(stage, total=len(jobs))
    todo = []
    for job in jobs:
        if not force and is_complete(job.artifact_dir, job.key):
            catalog.record(stage, job.scan_id, "cached", key=job.key, artifact=job.artifact_dir)
            summary.cached += 1
        else:
            todo.append(job)
    results = run_batch(partial(_run_job, fn), todo, workers=workers, dask_scheduler=dask_scheduler, desc=stage)
    for job, res, err in results:
        if res is None:  # the wrapper itself failed (worker lost, unpicklable payload)
            res = {"status": "failed", "seconds": None, "metrics": {}, "error": err}
        catalog.record(stage, job.scan_id, res["status"], key=job.key, seconds=res["seconds"], error=res["error"],
                       artifact=job.artifact_dir, metrics=res["metrics"])
        if res["status"] == "ok":
            summary.ok += 1
            summary.seconds += res["seconds"] or 0.0
        else:
            summary.failed += 1
            summary.errors[job.scan_id] = res["error"]
    summary.wall_seconds = time.perf_counter() - t0
    return summary
