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
from facefit.deferred_imports import lazy_exports

# the names each submodule gives, imported on first use: `facefit fit` needs only the atomic writers of
# cache, not the catalog (sqlite3), the executors (concurrent.futures, logging) or the stage runner
_SOURCES = {
    "cache": ("artifact_key", "atomic_dir", "atomic_path", "atomic_write_bytes", "atomic_write_json",
              "atomic_write_text", "check_writable_folder", "file_digest", "is_complete", "mark_complete"),
    "catalog": ("Catalog",),
    "executors": ("run_batch",),
    "layout": ("DatabaseLayout",),
    "stage": ("StageJob", "StageRecord", "StageSummary", "run_stage"),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _SOURCES)
