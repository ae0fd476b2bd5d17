"""The bottom layer of every stage: the artifact cache, the catalog, the executors, the stage runner
and the database layout. Nothing here imports a stage; commands (facefit/*_cmd.py, <area>/*_cmd.py)
sit above it.

cache:     atomic writes (the one writer), file digests, artifact keys, `.key` completion markers
catalog:   Catalog(db_dir): scans, per-stage results and claims in DB/catalog.sqlite
executors: run_batch(fn, items, workers, dask_scheduler) with per-item error capture
stage:     run_stage(stage, catalog, jobs, fn): skip complete jobs, claim, run, record every one
layout:    DatabaseLayout(db): the folder names (scans/, truth/, fits/, model/, textures/); the scan a fit names
config:    the [pipeline] and [demo] sections
"""
from .cache import (
    artifact_key,
    atomic_dir,
    atomic_path,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    check_writable_folder,
    file_digest,
    is_complete,
    mark_complete,
)
from .catalog import Catalog
from .executors import run_batch
from .layout import DatabaseLayout
from .stage import StageJob, StageRecord, StageSummary, run_stage

__all__ = [
    "artifact_key", "atomic_dir", "atomic_path", "atomic_write_bytes", "atomic_write_json", "atomic_write_text",
    "check_writable_folder", "file_digest", "is_complete", "mark_complete", "Catalog", "run_batch",
    "DatabaseLayout", "StageJob", "StageRecord", "StageSummary", "run_stage",
]
