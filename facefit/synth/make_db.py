"""Simulate a database of scans with ground truth (`facefit make-db`, synth/make_db_cmd.py).

Layout (all mm):
  DB/catalog.sqlite
  DB/scans/<id>/scan.obj, scan.mtl, scan.png     the scan, colour image, per-vertex uv
  DB/truth/<id>/head.ply        the subject's head in the generic topology, in the scan's frame
               /landmarks.json  every annotated landmark and feature point, in the scan's frame
               /pose.json       {"scan_from_subject": 4x4}
               /subject.json    the subject's parameters
               /albedo.png      the subject's albedo in MakeHuman UV space
The stage runs through pipeline/stage.run_stage: a scan whose folders carry the current cache key
(same subject, configuration, code version) is skipped.
"""
from __future__ import annotations

import json
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from ..config import load_config, section
from ..errors import FacefitError, check
from ..pipeline.stage import StageJob

STAGE = "make-db"
# what the truth's landmarks are, in the scan key: a database made under other rules is made again
TRUTH_RULES = "annotated vertices; prn = Farkas' pronasale on the subject's surface"
SCAN_FILE = "scan.obj"
RESOLUTIONS = ("full", "low")


def _max_rss_mb() -> float:
    """This process's peak resident memory in MB (Linux reports KB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def scan_key(params: dict, resolution: str, cfg: dict, scanner: str) -> str:
    """The cache key of one scan: subject parameters, resolution, scanner, the synth / scanner / generic
    config, code version."""
    from ..pipeline.cache import artifact_key

    sections = {k: cfg[k] for k in ("synth", "scanner", "generic", "assets", "annotation")}
    return artifact_key(STAGE, [json.dumps(params, sort_keys=True), resolution, scanner, TRUTH_RULES], sections)


def anatomical_pronasale(subject_vertices: np.ndarray, faces: np.ndarray, prn_index: int, head) -> np.ndarray:
    """(3,) Farkas' pronasale of a subject's head (vertices (n, 3) in the generic topology, any frame;
    faces (m, 3)), in the same frame: the front-most point of the nasal tip in the subject's OWN
    Frankfurt frame (its tragions and orbitales) near its prn vertex. The generic's prn vertex, carried
    by MakeHuman's targets, slides 2.6-3.4 mm down the tip's lower slope (docs/annotations.md), so the
    truth follows the landmark's definition, not the vertex."""
    from ..mesh import apply_transform
    from ..register.shape_evidence import farkas_pronasale

    to_head = head.head_frame(subject_vertices)
    V = apply_transform(to_head, subject_vertices)
    return apply_transform(np.linalg.inv(to_head), farkas_pronasale(V, faces, V[prn_index])[None])[0]


def truth_landmarks(head_vertices: np.ndarray) -> tuple[dict[str, list], dict[str, list[str]]]:
    """Every annotated point of the generic head at the subject's head vertices (n, 3), except prn:
    Farkas' pronasale on the subject's surface (anatomical_pronasale).

    Returns ({name: [x, y, z]}, {kind: [names]}); kinds without an annotation file are left out.
    """
    from ..generic import load_generic_head

    head = load_generic_head()
    points, groups = {}, {}
    for kind in ("landmarks", "feature_points", "ear_points"):
        try:
            idx = head.points(kind)
        except FacefitError:
            continue
        groups[kind] = list(idx)
        for name, i in idx.items():
            points[name] = [round(float(c), 4) for c in head_vertices[i]]
    if "prn" in points:
        prn = anatomical_pronasale(head_vertices, head.faces, head.points("landmarks")["prn"], head)
        points["prn"] = [round(float(c), 4) for c in prn]
    return points, groups


def make_one(job: StageJob) -> dict:
    """Simulate and write one subject's scan (job.artifact_dir) and truth (job.also[0]); add the scan
    to the catalog. job.payload: {db, params, resolution, scanner}. Runs in a worker process; the
    stage runner writes the keys. Returns the catalog metrics {"timings": {step: s}, "meta", "worker"}."""
    from ..generic import load_generic_head
    from ..head_config import AnnotationConfig
    from ..io import write_mesh
    from ..io.images import encode_png
    from ..mesh import Mesh, apply_transform
    from ..pipeline.cache import atomic_write_bytes, atomic_write_json
    from ..pipeline.catalog import Catalog
    from . import albedo as alb
    from .config import ScannerConfig, StructuredLightConfig, SynthConfig
    from .population import subject_base_vertices
    from .scanner import scan_subject

    cfg = load_config()
    t0 = time.perf_counter()
    task = job.payload
    params = task["params"]
    scan_dir, truth_dir = Path(job.artifact_dir), Path(job.also[0])
    meta = scan_meta(task)
    timings = {}
    base = subject_base_vertices(params, cfg["synth"])
    head = load_generic_head()
    head_v = head.from_base(base)
    timings["population"] = time.perf_counter() - t0

    t = time.perf_counter()
    eyes = alb.eye_centers(base)
    brow_h = alb.brow_height(head_v, eyes)
    synth = section(cfg, "synth", SynthConfig)
    lash_root_mm = section(cfg, "annotation", AnnotationConfig).lash_root_mm  # the caruncle's lid margins
    size = synth.albedo_size if task["resolution"] == "full" else synth.albedo_size_low
    albedo = alb.paint_albedo(base, params, size, synth, brow_h, lash_root_mm)
    timings["albedo"] = time.perf_counter() - t

    t = time.perf_counter()
    scan, scan_times = scan_subject(base, params, task["resolution"], section(cfg, "scanner", ScannerConfig), synth,
                                    brow_h, task["scanner"],
                                    section(cfg, "scanner.structured_light", StructuredLightConfig), lash_root_mm)
    timings["scan"] = time.perf_counter() - t

    t = time.perf_counter()
    scan_dir.mkdir(parents=True, exist_ok=True)
    truth_dir.mkdir(parents=True, exist_ok=True)
    T = scan.scan_from_subject
    write_mesh(scan_dir / SCAN_FILE, scan.mesh)
    timings["write_scan"] = time.perf_counter() - t
    t = time.perf_counter()
    write_mesh(truth_dir / "head.ply", Mesh(apply_transform(T, head_v), head.faces))
    points, groups = truth_landmarks(apply_transform(T, head_v))
    atomic_write_json(truth_dir / "landmarks.json", {"units": "mm", "landmarks": points, "groups": groups})
    atomic_write_json(truth_dir / "pose.json", {"scan_from_subject": T.tolist()})
    atomic_write_json(truth_dir / "subject.json", params)
    atomic_write_bytes(truth_dir / "albedo.png", encode_png(albedo))
    meta.update(scan.info)
    meta["n_vertices"] = scan.mesh.n_vertices
    meta["n_faces"] = len(scan.mesh.faces)
    timings["write_truth"] = time.perf_counter() - t
    Catalog(task["db"]).add_scan(job.scan_id, scan_dir / SCAN_FILE, source="synthetic", meta=meta)
    worker = {"pid": os.getpid(), "cpu_s": time.process_time(), "max_rss_mb": _max_rss_mb(),
              "scan_parts": scan_times}
    return {"timings": timings, "meta": meta, "worker": worker}


def scan_meta(task: dict) -> dict:
    """The catalog's description of one simulated scan (before its scan info is added)."""
    p = task["params"]
    return {"subject": p["id"], "seed": task["seed"], "index": task["index"], "resolution": task["resolution"],
            "scanner": task["scanner"]}


@contextmanager
def single_threaded_blas(active: bool = True) -> Iterator[None]:
    """While active, processes started here get one BLAS thread each (unless the user set a count).

    The synth products are tall-thin ((n, 3) @ (3, k)): a multi-threaded BLAS spins its threads for
    ~10x the CPU time of one thread, and the workers already fill the cores.
    """
    names = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS") if active else ()
    added = [k for k in names if k not in os.environ]
    for k in added:
        os.environ[k] = "1"
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


def make_db(out: str | Path, n: int = 186, seed: int = 0, workers: int = 1, resolution: str = "full",
            dask_scheduler: str | None = None, first: int = 0, scanner: str | None = None,
            force: bool = False) -> list[dict]:
    """Simulate subjects first .. first + n - 1 into the database folder `out` (scans/, truth/, the
    catalog) through the stage runner: a complete scan is skipped, every outcome is recorded.

    scanner: "cylindrical" or "structured-light" (facefit.synth.scanner.SCANNERS); default [scanner] kind.
    Returns one dict per subject: {"id", "skipped", "key", "timings", "meta", "worker"}, or {"id", "error"}.
    """
    from ..pipeline.cache import check_writable_folder
    from ..pipeline.catalog import Catalog
    from ..pipeline.layout import DatabaseLayout
    from ..pipeline.stage import run_stage
    from .config import ScannerConfig, SynthConfig
    from .population import sample_subject
    from .scanner import SCANNERS

    check(isinstance(n, int) and n >= 1, f"--n {n}: give at least one subject")
    check(isinstance(first, int) and first >= 0, f"--first {first}: give 0 or more")
    check(isinstance(workers, int) and workers >= 1, f"--workers {workers}: give 1 or more worker processes")
    check(resolution in RESOLUTIONS, f"resolution '{resolution}' is unknown: use {' or '.join(RESOLUTIONS)}")
    cfg = load_config()
    scanner = scanner or section(cfg, "scanner", ScannerConfig).kind
    check(scanner in SCANNERS, f"scanner '{scanner}' is unknown: use one of {', '.join(SCANNERS)}")
    section(cfg, "synth", SynthConfig)
    layout = DatabaseLayout(out)
    check_writable_folder(layout.root, "--out")
    catalog = Catalog(layout.root)
    jobs = []
    for i in range(first, first + n):
        params = sample_subject(i, seed, cfg["synth"])
        sid = params["id"]
        task = {"db": str(layout.root), "params": params, "index": i, "seed": int(seed), "resolution": resolution,
                "scanner": scanner}
        jobs.append(StageJob(sid, layout.scan_dir(sid), scan_key(params, resolution, cfg, scanner), task,
                             also=(layout.truth_dir(sid),)))
    with single_threaded_blas(workers > 1 and dask_scheduler is None):
        # worker processes are reused across scans: the per-process caches (stacked targets, UV raster,
        # scene topology) are made once per worker
        summary = run_stage(STAGE, catalog, jobs, make_one, workers=workers, dask_scheduler=dask_scheduler,
                            force=force)
    known = {s["scan_id"] for s in catalog.scans()}
    report = []
    for job, rec in zip(jobs, summary.records):
        if rec.status in ("failed", "skipped"):
            report.append({"id": rec.scan_id, "error": rec.error})
            continue
        if rec.scan_id not in known:  # complete on disk, but not in this catalog (a new or lost one)
            catalog.add_scan(rec.scan_id, Path(job.artifact_dir) / SCAN_FILE, source="synthetic",
                             meta=rec.metrics.get("meta") or scan_meta(job.payload))
        report.append({"id": rec.scan_id, "skipped": rec.status == "cached", "key": rec.key,
                       "timings": rec.metrics.get("timings", {}) if rec.status == "ok" else {},
                       "meta": rec.metrics.get("meta") or scan_meta(job.payload),
                       "worker": rec.metrics.get("worker") if rec.status == "ok" else None})
    return report
