"""Stages, the artifact cache, the catalog and the executors (process pool, Dask).

cache:     atomic writes, file digests, artifact keys, `.key` completion markers
catalog:   Catalog(db_dir): scans and per-stage results in DB/catalog.sqlite
executors: run_batch(fn, items, workers, dask_scheduler) with per-item error capture
stage:     run_stage(stage, catalog, jobs, fn): skip cached items, run the rest, record all
demo:      `facefit demo`, the main job on the embedded default data
"""
from .cache import (
                    artifact_key,
                    atomic_dir,
                    atomic_path,
                    atomic_write_bytes,
                    atomic_write_json,
                    atomic_write_text,
                    file_digest,
                    is_complete,
                    mark_complete,
)
from .catalog import Catalog
from .executors import run_batch
from .stage import StageJob, StageSummary, run_stage

__all__ = [
    "artifact_key", "atomic_dir", "atomic_path", "atomic_write_bytes", "atomic_write_json", "atomic_write_text",
    "file_digest", "is_complete", "mark_complete", "Catalog", "run_batch", "StageJob", "StageSummary", "run_stage",
]
