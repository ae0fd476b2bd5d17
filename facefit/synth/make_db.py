"""`facefit make-db`: simulate a database of Cyberware-like scans with ground truth.

Layout (all mm):
  DB/catalog.sqlite
  DB/scans/<id>/scan.obj, scan.mtl, scan.png     the scan, colour image, per-vertex uv
  DB/truth/<id>/head.ply        the subject's head in the generic topology, in the scan's frame
               /landmarks.json  every annotated landmark and feature point, in the scan's frame
               /pose.json       {"scan_from_subject": 4x4}
               /subject.json    the subject's parameters
               /albedo.png      the subject's albedo in MakeHuman UV space
A scan whose folders carry the current cache key (same subject, configuration, code version) is skipped.
"""
from __future__ import annotations

import json
import os
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..config import load_config
from ..errors import FacefitError

STAGE = "make-db"


def add_arguments(parser) -> None:
    parser.add_argument("--n", type=int, default=186, help="number of subjects (default 186, as the USF database)")
    parser.add_argument("--out", required=True, help="database folder (created)")
    parser.add_argument("--seed", type=int, default=0, help="population seed (default 0)")
    parser.add_argument("--workers", type=int, default=0, help="processes (default: [pipeline] workers / all CPUs)")
    parser.add_argument("--dask-scheduler", default=None, help="dask.distributed scheduler address (optional)")
    parser.add_argument("--resolution", choices=["full", "low"], default="full",
                        help="full: 360 x 524 grid and 1024 albedo; low: a small grid for fast fixtures")
    parser.add_argument("--first", type=int, default=0, help="index of the first subject (default 0)")
    parser.add_argument("--scanner", choices=["cylindrical", "structured-light"], default=None,
                        help="cylindrical (Cyberware-like, 360 degrees) or structured-light (frontal camera and "
                             "projector); default [scanner] kind")


def _encode_png(image: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise FacefitError("could not encode a PNG image")
    return buf.tobytes()


def _max_rss_mb() -> float:
    """This process's peak resident memory in MB (Linux reports KB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def scan_key(params: dict, resolution: str, cfg: dict, scanner: str) -> str:
    """The cache key of one scan: subject parameters, resolution, scanner, the synth / scanner / generic
    config, code version."""
    from ..pipeline.cache import artifact_key

    section = {k: cfg.get(k) for k in ("synth", "scanner", "generic", "assets")}
    return artifact_key(STAGE, [json.dumps(params, sort_keys=True), resolution, scanner], section)


def truth_landmarks(head_vertices: np.ndarray) -> tuple[dict[str, list], dict[str, list[str]]]:
    """Every annotated point of the generic head at the subject's head vertices (n, 3).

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
    return points, groups


def make_one(job: dict) -> dict:
    """Simulate and write one subject's scan and truth. job: {index, seed, out, resolution, scanner}.

    Returns {"id", "skipped", "key", "timings": {stage: s}, "meta"}. Runs in a worker process.
    """
    from ..generic import load_generic_head
    from ..io import write_mesh
    from ..mesh import Mesh, apply_transform
    from ..pipeline.cache import atomic_write_bytes, atomic_write_json, is_complete, mark_complete
    from . import albedo as alb
    from .population import sample_subject, subject_base_vertices
    from .scanner import scan_subject

    cfg = load_config()
    t0 = time.perf_counter()
    params = sample_subject(job["index"], job["seed"], cfg["synth"])
    sid = params["id"]
    out = Path(job["out"])
    scan_dir, truth_dir = out / "scans" / sid, out / "truth" / sid
    key = scan_key(params, job["resolution"], cfg, job["scanner"])
    meta = {"subject": sid, "seed": job["seed"], "index": job["index"], "resolution": job["resolution"],
            "scanner": job["scanner"]}
    if is_complete(scan_dir, key) and is_complete(truth_dir, key):
        return {"id": sid, "skipped": True, "key": key, "timings": {}, "meta": meta}
    timings = {}
    base = subject_base_vertices(params, cfg["synth"])
    head = load_generic_head()
    head_v = head.from_base(base)
    timings["population"] = time.perf_counter() - t0

    t = time.perf_counter()
    eyes = alb.eye_centers(base)
    brow_h = alb.brow_height(head_v, eyes)
    size = cfg["synth"]["albedo_size"] if job["resolution"] == "full" else cfg["synth"]["albedo_size_low"]
    albedo = alb.paint_albedo(base, params, size, cfg["synth"], brow_h)
    timings["albedo"] = time.perf_counter() - t

    t = time.perf_counter()
    scan, scan_times = scan_subject(base, params, job["resolution"], cfg["scanner"], cfg["synth"], brow_h,
                                    job["scanner"])
    timings["scan"] = time.perf_counter() - t

    t = time.perf_counter()
    scan_dir.mkdir(parents=True, exist_ok=True)
    truth_dir.mkdir(parents=True, exist_ok=True)
    T = scan.scan_from_subject
    write_mesh(scan_dir / "scan.obj", scan.mesh)
    timings["write_scan"] = time.perf_counter() - t
    t = time.perf_counter()
    write_mesh(truth_dir / "head.ply", Mesh(apply_transform(T, head_v), head.faces))
    points, groups = truth_landmarks(apply_transform(T, head_v))
    atomic_write_json(truth_dir / "landmarks.json", {"units": "mm", "landmarks": points, "groups": groups})
    atomic_write_json(truth_dir / "pose.json", {"scan_from_subject": T.tolist()})
    atomic_write_json(truth_dir / "subject.json", params)
    atomic_write_bytes(truth_dir / "albedo.png", _encode_png(albedo))
    meta.update(scan.info)
    meta["n_vertices"] = scan.mesh.n_vertices
    meta["n_faces"] = len(scan.mesh.faces)
    # the key files go last: a folder is complete only once everything in it is written
    mark_complete(truth_dir, key)
    mark_complete(scan_dir, key)
    timings["write_truth"] = time.perf_counter() - t
    worker = {"pid": os.getpid(), "cpu_s": time.process_time(), "max_rss_mb": _max_rss_mb(),
              "scan_parts": scan_times}
    return {"id": sid, "skipped": False, "key": key, "timings": timings, "meta": meta, "worker": worker}


@contextmanager
def single_threaded_blas(active: bool = True):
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
            dask_scheduler: str | None = None, first: int = 0, scanner: str | None = None) -> list[dict]:
    """Simulate n subjects' scans into the database folder `out` and record them in its catalog.

    scanner: "cylindrical" or "structured-light" (facefit.synth.scanner.SCANNERS); default [scanner] kind.

    Returns one dict per subject as make_one (or {"id", "error"} for a failed one).
    """
    from ..pipeline.catalog import Catalog
    from ..pipeline.executors import run_batch

    if n < 1:
        raise FacefitError(f"--n {n}: give at least one subject")
    if resolution not in ("full", "low"):
        raise FacefitError(f"resolution '{resolution}' is unknown: use full or low")
    from .scanner import SCANNERS

    scanner = scanner or load_config()["scanner"]["kind"]
    if scanner not in SCANNERS:
        raise FacefitError(f"scanner '{scanner}' is unknown: use one of {', '.join(SCANNERS)}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FacefitError(f"{out} is a file: give a folder for the database")
    out.mkdir(parents=True, exist_ok=True)
    jobs = [{"index": i, "seed": int(seed), "out": str(out), "resolution": resolution, "scanner": scanner}
            for i in range(first, first + n)]
    with single_threaded_blas(workers > 1 and dask_scheduler is None):
        # worker processes are reused across scans: the per-process caches (stacked targets, UV raster,
        # scene topology) are made once per worker
        results = run_batch(make_one, jobs, workers=workers, dask_scheduler=dask_scheduler, desc="make-db")
    catalog = Catalog(out)
    report = []
    for job, res, err in results:
        sid = f"s{job['index']:04d}"
        if err is not None:
            catalog.record(STAGE, sid, "failed", error=err)
            report.append({"id": sid, "error": err})
            continue
        catalog.add_scan(sid, out / "scans" / sid / "scan.obj", source="synthetic", meta=res["meta"])
        if res["skipped"]:
            catalog.record(STAGE, sid, "cached", key=res["key"], artifact=str(Path("scans") / sid))
        else:
            catalog.record(STAGE, sid, "ok", key=res["key"], seconds=float(sum(res["timings"].values())),
                           artifact=str(Path("scans") / sid), metrics=res["timings"])
        report.append(res)
    return report


def run(args) -> int:
    import sys

    from ..pipeline.executors import default_workers

    t = time.perf_counter()
    report = make_db(args.out, args.n, args.seed, default_workers(args.workers), args.resolution,
                     args.dask_scheduler, args.first, args.scanner)
    failed = [r for r in report if "error" in r]
    made = sum(1 for r in report if not r.get("skipped") and "error" not in r)
    skipped = sum(1 for r in report if r.get("skipped"))
    print(f"make-db: {made} scans made, {skipped} already complete, {len(failed)} failed, "
          f"{time.perf_counter() - t:.1f} s -> {args.out}")
    for r in failed:
        print(f"  {r['id']}: {r['error']}", file=sys.stderr)
    return 1 if failed else 0
