"""Texture every fit of a database (`facefit texture DB`): DB/fits/<id>/ with its own scan -> DB/textures/<id>/.

The per-fit body is texture_cmd.texture_one (the files `facefit texture FIT --scan SCAN --out DIR`
writes), run through the stage runner (pipeline/stage.run_stage, stage "texture"): cached by key (the
fit's files, the scan's files, the annotation files, the [texture] section with its ears, the
version), claimed, recorded in the catalog, a progress bar, a process pool or Dask. A fit whose scan
has no colour image (or any other bad input) is recorded failed with its one-line reason; the
others go on.
"""
from __future__ import annotations

from pathlib import Path

from ..errors import check
from ..pipeline.layout import DatabaseLayout
from ..pipeline.stage import StageJob, StageSummary, run_stage

STAGE = "texture"
FIT_KEY_FILES = ("fit.npz", "report.json")  # what the texture reads of a fit


def texture_metrics(report: dict) -> dict:
    """Catalog metrics of a texture report (texture.json): texel counts, ears, seconds."""
    t = report.get("texture") or {}
    ears = report.get("ears") or {}
    out = {k: t[k] for k in ("seen_texels", "filled_texels", "removed_texels") if isinstance(t.get(k), (int, float))}
    out["ears"] = list(ears.get("sides", []))
    if not ears.get("done", True):
        out["ears_reason"] = ears.get("reason")
    secs = report.get("seconds")
    if isinstance(secs, dict):
        out["step_seconds"] = {k: float(v) for k, v in secs.items() if isinstance(v, (int, float))}
    return out


def texture_job(job: StageJob) -> dict:
    """Texture one fit into job.artifact_dir (in a worker; the runner writes the key and the catalog
    row). job.payload: fit_dir, scan_path, units. Returns the catalog metrics."""
    from ..pipeline.cache import atomic_dir
    from ..register.fit import FitResult
    from .texture_cmd import texture_one

    task = job.payload
    fit = FitResult.load(task["fit_dir"])
    with atomic_dir(job.artifact_dir) as tmp:  # the folder appears whole or not at all
        report = texture_one(fit, task["scan_path"], tmp, task["units"])
    return texture_metrics(report)


def fitted_scans(db_dir: str | Path) -> list[tuple[str, Path, Path]]:
    """(scan id, fit folder, scan path) of every catalog scan whose newest register attempt is ok or
    cached and whose fit folder holds fit.npz, in catalog order."""
    from ..pipeline.catalog import Catalog

    layout = DatabaseLayout(db_dir)
    check(layout.root.is_dir(), f"database folder {layout.root} not found: give a folder made by `facefit make-db`")
    check(layout.is_database(), f"{layout.root} has no {layout.catalog.name}: give a database folder "
                                "(`facefit make-db`, then `facefit register`)")
    cat = Catalog(layout.root)
    out = []
    for s in cat.scans():
        rec = cat.latest("register", s["scan_id"])
        fit_dir = layout.fit_dir(s["scan_id"])
        if rec is not None and rec["status"] in ("ok", "cached") and (fit_dir / "fit.npz").is_file():
            out.append((s["scan_id"], fit_dir, layout.root / s["path"]))
    return out


def plan_texture_jobs(db_dir: str | Path, cfg: dict, units: str = "auto") -> list[StageJob]:
    """One StageJob per ok fit of the database, its key from the fit's and the scan's files, the
    generic head's annotation files and the [texture] section."""
    from ..pipeline.cache import artifact_key
    from ..register.batch import annotation_files, scan_input_files

    layout = DatabaseLayout(db_dir)
    fits = fitted_scans(layout.root)
    check(fits, f"{layout.root} has no ok fits: run `facefit register {layout.root}` first")
    key_config = {"texture": cfg.get("texture", {}), "units": units}
    annotations = annotation_files()
    jobs = []
    for sid, fit_dir, scan_path in fits:
        scan_inputs = scan_input_files(scan_path) if scan_path.is_file() else [f"missing {scan_path}"]
        inputs = [*(fit_dir / f for f in FIT_KEY_FILES), *scan_inputs, *annotations]
        payload = {"fit_dir": str(fit_dir), "scan_path": str(scan_path), "units": units}
        jobs.append(StageJob(sid, layout.texture_dir(sid), artifact_key(STAGE, inputs, key_config), payload))
    return jobs


def texture_database(db_dir: str | Path, workers: int = 1, dask_scheduler: str | None = None, force: bool = False,
                     cfg: dict | None = None, units: str = "auto") -> StageSummary:
    """Texture every ok fit of db_dir into db_dir/textures/<id>/ through the stage runner. Returns
    the StageSummary (one record per fit, in catalog order)."""
    from ..config import load_config
    from ..pipeline.catalog import Catalog

    check(isinstance(workers, int) and workers >= 1, f"--workers {workers} is not a positive number: give 1 or more")
    cfg = cfg or load_config()
    jobs = plan_texture_jobs(db_dir, cfg, units=units)
    return run_stage(STAGE, Catalog(db_dir), jobs, texture_job, workers=workers, dask_scheduler=dask_scheduler,
                     force=force)


def summary_text(summary: StageSummary) -> str:
    """A short account of texture_database's summary (stdout of `facefit texture DB`)."""
    lines = [summary.line()]
    ok = [r for r in summary.records if r.status == "ok" and r.metrics]
    if ok:
        secs = [r.seconds for r in ok]
        lines.append(f"  {sum(secs) / len(secs):.1f} s a fit (max {max(secs):.1f} s); ears on "
                     f"{sum(len(r.metrics.get('ears', [])) == 2 for r in ok)} of {len(ok)} fits")
    for r in summary.records:
        if r.status in ("failed", "skipped"):
            lines.append(f"  {r.scan_id}: {r.status}: {r.error}")
    return "\n".join(lines)
