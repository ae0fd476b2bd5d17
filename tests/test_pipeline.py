"""The pipeline plumbing: atomic writes, artifact keys, the catalog under concurrency, executors."""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import sqlite3
from pathlib import Path

import pytest

import facefit
from facefit.errors import FacefitError
from facefit.pipeline.cache import (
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
from facefit.pipeline.catalog import Catalog
from facefit.pipeline.executors import run_batch
from facefit.pipeline.stage import StageJob, run_stage


# helpers run in worker processes: module level so that spawn can pickle them -------------------
def square_or_fail(x):
    if x % 3 == 0:
        raise ValueError(f"item {x} is divisible by three")
    return x * x


def square_or_die(x):
    if x == 4:
        os._exit(3)  # a worker crash (segfault, out of memory), not an exception
    return x * x


def record_many(args):
    db_dir, worker, n = args
    cat = Catalog(db_dir)
    for i in range(n):
        cat.record("stress", f"w{worker}-{i:03d}", "ok", seconds=0.001 * i, metrics={"i": i, "worker": worker})
    return n


def write_artifact(job):
    if job.payload == "bad":
        raise RuntimeError("this scan is broken")
    with atomic_dir(job.artifact_dir) as tmp:
        (tmp / "out.txt").write_text(f"{job.scan_id}\n")
    return {"length": len(job.scan_id)}


def blas_threads(_):
    return os.environ.get("OPENBLAS_NUM_THREADS"), os.environ.get("OMP_NUM_THREADS")


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp." in p.name)


# atomic writes --------------------------------------------------------------------------------
def test_atomic_writes_roundtrip(tmp_path):
    atomic_write_text(tmp_path / "a.txt", "hello")
    atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01")
    atomic_write_json(tmp_path / "sub" / "c.json", {"x": [1, 2], "y": Path("p")})
    assert (tmp_path / "a.txt").read_text() == "hello"
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    assert json.loads((tmp_path / "sub" / "c.json").read_text()) == {"x": [1, 2], "y": "p"}
    assert _leftovers(tmp_path) == []


def test_atomic_path_leaves_old_file_when_writer_raises(tmp_path):
    target = tmp_path / "mesh.obj"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            assert tmp.parent == tmp_path and tmp.suffix == ".obj" and tmp != target
            tmp.write_text("half a mesh")
            raise RuntimeError("writer crashed")
    assert target.read_text() == "old"
    assert _leftovers(tmp_path) == []
    # and no file at all when there was none before
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "new.ply") as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("crash")
    assert not (tmp_path / "new.ply").exists()
    assert _leftovers(tmp_path) == []


def test_atomic_write_json_unserialisable_leaves_nothing(tmp_path):
    with pytest.raises(TypeError):
        atomic_write_json(tmp_path / "bad.json", {"x": object()})
    assert list(tmp_path.iterdir()) == []


def test_atomic_dir_replaces_whole_folder_or_nothing(tmp_path):
    target = tmp_path / "fit"
    with atomic_dir(target) as tmp:
        (tmp / "a.txt").write_text("1")
        (tmp / "b.txt").write_text("2")
    assert sorted(p.name for p in target.iterdir()) == ["a.txt", "b.txt"]
    with pytest.raises(RuntimeError):
        with atomic_dir(target) as tmp:
            (tmp / "a.txt").write_text("new")
            raise RuntimeError("crash midway")
    assert (target / "a.txt").read_text() == "1" and (target / "b.txt").exists()
    with atomic_dir(target) as tmp:
        (tmp / "c.txt").write_text("3")
    assert sorted(p.name for p in target.iterdir()) == ["c.txt"]  # old contents gone
    assert _leftovers(tmp_path) == []


# keys and completion --------------------------------------------------------------------------
def test_artifact_key_changes_with_inputs_config_and_version(tmp_path, monkeypatch):
    f = tmp_path / "scan.obj"
    f.write_text("v 0 0 0\n")
    base = artifact_key("register", [f, "s001"], {"tau": 0.98})
    assert base == artifact_key("register", [f, "s001"], {"tau": 0.98})
    assert len(base) == 64 and int(base, 16) >= 0
    assert base != artifact_key("fit", [f, "s001"], {"tau": 0.98})          # stage
    assert base != artifact_key("register", [f, "s002"], {"tau": 0.98})     # a string input
    assert base != artifact_key("register", ["s001", f], {"tau": 0.98})     # order
    assert base != artifact_key("register", [f, "s001"], {"tau": 0.97})     # config
    assert artifact_key("r", [], {"a": 1, "b": 2}) == artifact_key("r", [], {"b": 2, "a": 1})  # dict order is not
    f.write_text("v 0 0 1\n")
    changed = artifact_key("register", [f, "s001"], {"tau": 0.98})
    assert changed != base                                                   # file contents
    assert artifact_key("r", [b"abc"], {}) != artifact_key("r", [b"abd"], {})
    monkeypatch.setattr(facefit, "__version__", "999.0")
    assert artifact_key("register", [f, "s001"], {"tau": 0.98}) != changed   # code version


def test_artifact_key_hashes_folders_and_rejects_bad_inputs(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    (d / "x.txt").write_text("1")
    k1 = artifact_key("s", [d], {})
    (d / "x.txt").write_text("2")
    assert artifact_key("s", [d], {}) != k1
    with pytest.raises(FacefitError):
        artifact_key("s", [3.5], {})
    with pytest.raises(FacefitError):
        artifact_key("s", [tmp_path / "missing.obj"], {})


def test_file_digest_and_completion_marker(tmp_path):
    f = tmp_path / "x.bin"
    f.write_bytes(b"abc")
    assert file_digest(f) == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    art = tmp_path / "art"
    assert not is_complete(art, "k1")
    with pytest.raises(FacefitError):
        mark_complete(art, "k1")
    art.mkdir()
    mark_complete(art, "k1")
    assert is_complete(art, "k1") and not is_complete(art, "k2")


# catalog -------------------------------------------------------------------------------------
def test_catalog_scans_results_and_queries(tmp_path, monkeypatch):
    cat = Catalog(tmp_path)
    cat.add_scan("s002", tmp_path / "scans" / "s002" / "scan.obj", meta={"age": 30})
    cat.add_scan("s001", "scans/s001/scan.obj", source="user")
    cat.add_scan("s001", "scans/s001/scan.ply", source="user")   # upsert
    scans = cat.scans()
    assert [s["scan_id"] for s in scans] == ["s001", "s002"]
    assert scans[0]["path"] == "scans/s001/scan.ply" and scans[1]["path"] == "scans/s002/scan.obj"
    assert scans[1]["meta"] == {"age": 30} and scans[0]["source"] == "user"
    assert cat.scan_path("s002") == tmp_path / "scans" / "s002" / "scan.obj"
    # a relative path given from the working directory is made relative to the database folder
    monkeypatch.chdir(tmp_path.parent)
    cat.add_scan("s003", Path(tmp_path.name) / "scans" / "s003" / "scan.obj")
    assert cat.scans()[2]["path"] == "scans/s003/scan.obj"
    cat.record("register", "s001", "failed", seconds=1.5, error="no face found: check the scan")
    cat.record("register", "s001", "ok", key="k", seconds=2.0, metrics={"rms": 0.7})
    cat.record("register", "s002", "failed", error="boom")
    cat.record("texture", "s001", "ok")
    assert len(cat.results("register")) == 3
    assert [r["scan_id"] for r in cat.results("register", "failed")] == ["s001", "s002"]
    assert [r["scan_id"] for r in cat.results("register", "failed", latest_only=True)] == ["s002"]
    latest = cat.latest("register", "s001")
    assert latest["status"] == "ok" and latest["metrics"] == {"rms": 0.7} and latest["seconds"] == 2.0
    assert cat.latest("register", "s999") is None
    assert cat.counts("register") == {"ok": 1, "failed": 1}
    assert cat.stages() == ["register", "texture"]
    with pytest.raises(FacefitError):
        cat.record("register", "s001", "done")
    with pytest.raises(FacefitError):
        cat.scan_path("nope")
    # reopening sees the same data; the file is in WAL mode
    assert len(Catalog(tmp_path).results()) == 4 and len(Catalog(tmp_path).scans()) == 3
    with sqlite3.connect(tmp_path / "catalog.sqlite") as con:
        assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_catalog_on_garbage_file_is_a_clear_error(tmp_path):
    (tmp_path / "catalog.sqlite").write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(FacefitError, match="not a facefit catalog"):
        Catalog(tmp_path)


def test_catalog_concurrent_writers(tmp_path):
    Catalog(tmp_path)
    n_workers, n_each = 4, 60
    ctx = mp.get_context("spawn")
    with ctx.Pool(n_workers) as pool:
        done = pool.map(record_many, [(str(tmp_path), w, n_each) for w in range(n_workers)])
    assert done == [n_each] * n_workers
    rows = Catalog(tmp_path).results("stress")
    assert len(rows) == n_workers * n_each
    assert len({r["scan_id"] for r in rows}) == n_workers * n_each
    assert len({r["pid"] for r in rows}) == n_workers
    assert sorted(r["metrics"]["i"] for r in rows if r["metrics"]["worker"] == 2) == list(range(n_each))


# executors -----------------------------------------------------------------------------------
@pytest.mark.parametrize("workers", [1, 2])
def test_run_batch_captures_errors_and_keeps_order(workers):
    items = list(range(10))
    out = run_batch(square_or_fail, items, workers=workers, desc="test")
    assert [o[0] for o in out] == items
    for x, res, err in out:
        if x % 3 == 0:
            assert res is None and err.startswith("ValueError: item") and "divisible by three" in err
        else:
            assert res == x * x and err is None


def test_run_batch_survives_a_dying_worker():
    out = run_batch(square_or_die, list(range(8)), workers=2)
    assert [o[0] for o in out] == list(range(8))
    assert [o[1] for o in out] == [0, 1, 4, 9, None, 25, 36, 49]
    assert "worker process died" in out[4][2]
    assert all(o[2] is None for i, o in enumerate(out) if i != 4)


def test_pool_workers_share_the_cores(monkeypatch):
    """Each of n spawned workers runs BLAS / OpenMP on cores // n threads; a user's setting wins."""
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.delenv(k, raising=False)
    per = str(max(1, (os.cpu_count() or 1) // 2))
    out = run_batch(blas_threads, [0, 1], workers=2)
    assert [o[1] for o in out] == [(per, per)] * 2
    assert "OPENBLAS_NUM_THREADS" not in os.environ  # the parent's environment is left as it was
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "3")
    out = run_batch(blas_threads, [0, 1], workers=2)
    assert [o[1][0] for o in out] == ["3", "3"]


def test_run_batch_rejects_bad_arguments():
    assert run_batch(square_or_fail, []) == []
    with pytest.raises(FacefitError):
        run_batch(square_or_fail, [1], workers=0)


def test_run_batch_on_dask_local_cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        out = run_batch(square_or_fail, list(range(7)), dask_scheduler=cluster.scheduler_address)
    assert [o[0] for o in out] == list(range(7))
    assert [o[1] for o in out] == [None, 1, 4, None, 16, 25, None]
    assert [o[2] is not None for o in out] == [True, False, False, True, False, False, True]


def test_run_batch_unreachable_dask_scheduler_is_a_clear_error(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    user_cfg = tmp_path / "fast.toml"
    user_cfg.write_text("[pipeline]\ndask_connect_timeout_s = 1.0\n")
    monkeypatch.setenv("FACEFIT_CONFIG", str(user_cfg))
    with pytest.raises(FacefitError, match="Dask scheduler"):
        run_batch(square_or_fail, [1], dask_scheduler="tcp://127.0.0.1:9")


# a stage: skip cached, resume, record ---------------------------------------------------------
def test_run_stage_records_and_resumes(tmp_path):
    import dataclasses

    cat = Catalog(tmp_path)
    jobs = [StageJob(f"s{i}", tmp_path / "art" / f"s{i}", artifact_key("demo", [f"s{i}"], {}),
                     payload="bad" if i == 2 else "good") for i in range(4)]
    first = run_stage("demo", cat, jobs, write_artifact)
    assert (first.ok, first.failed, first.cached) == (3, 1, 0)
    assert [r.scan_id for r in first.records] == ["s0", "s1", "s2", "s3"]
    assert "this scan is broken" in first.errors["s2"]
    assert (tmp_path / "art" / "s0" / "out.txt").read_text() == "s0\n"
    assert (tmp_path / "art" / "s0" / ".key").read_text().strip() == jobs[0].key
    assert not (tmp_path / "art" / "s2").exists()
    assert cat.latest("demo", "s1")["metrics"] == {"length": 2}
    assert cat.latest("demo", "s2")["status"] == "failed"
    assert cat.claims() == []  # every claim released
    # the rerun skips what is complete (logged with the metrics that made it) and retries the failure
    jobs[2] = dataclasses.replace(jobs[2], payload="good")
    second = run_stage("demo", cat, jobs, write_artifact)
    assert (second.ok, second.failed, second.cached) == (1, 0, 3)
    assert cat.counts("demo") == {"cached": 3, "ok": 1}
    assert cat.latest("demo", "s1")["metrics"] == {"length": 2}
    # a changed key (new config) reruns that item
    jobs[0] = dataclasses.replace(jobs[0], key=artifact_key("demo", ["s0"], {"changed": True}))
    third = run_stage("demo", cat, jobs, write_artifact)
    assert (third.ok, third.cached) == (1, 3)
    with pytest.raises(FacefitError):
        run_stage("demo", cat, jobs + jobs[:1], write_artifact)


def test_run_stage_leaves_a_scan_claimed_by_a_live_run_and_takes_over_a_dead_ones(tmp_path):
    """Two runs on one database share the work: a scan claimed by another live process is skipped
    (that run records it); a claim of a killed process is taken over and its temporaries removed."""
    cat = Catalog(tmp_path)
    jobs = [StageJob(f"s{i}", tmp_path / "art" / f"s{i}", artifact_key("demo", [f"s{i}"], {}), "good")
            for i in range(3)]
    live = mp.get_context("spawn").Process(target=_sleep, args=(30,))
    live.start()
    dead = mp.get_context("spawn").Process(target=_sleep, args=(0,))
    dead.start()
    dead.join()
    try:
        with sqlite3.connect(cat.path) as con:
            for sid, pid in (("s0", live.pid), ("s1", dead.pid)):
                con.execute("INSERT INTO claims VALUES ('demo', ?, ?, ?, ?)", (sid, __import__("socket").gethostname(),
                                                                               pid, 0.0))
        # the killed run's half-written folder of s1, and a stale one of a complete scan elsewhere
        (tmp_path / "art").mkdir()
        (tmp_path / "art" / f"s1.tmp.{dead.pid}.abcd1234").mkdir()
        summary = run_stage("demo", cat, jobs, write_artifact)
    finally:
        live.kill()
        live.join()
    assert [r.status for r in summary.records] == ["skipped", "ok", "ok"]
    assert str(live.pid) in summary.records[0].error
    assert not (tmp_path / "art" / "s0").exists() and (tmp_path / "art" / "s1" / ".key").is_file()
    assert sorted(p.name for p in (tmp_path / "art").iterdir()) == ["s1", "s2"]
    assert [c["scan_id"] for c in cat.claims()] == ["s0"]  # only the live run's claim is left
    # once that run is gone, the next run fits s0
    assert [r.status for r in run_stage("demo", cat, jobs, write_artifact).records] == ["ok", "cached", "cached"]


def _sleep(seconds):
    import time

    time.sleep(seconds)


# the demo's summary and pictures on a small simulated database --------------------------------
def test_demo_summary_and_pictures(small_db, tmp_path):
    import numpy as np

    from facefit.demo_cmd import picture_scans_and_fits
    from facefit.pipeline.catalog import stage_summary

    summary = stage_summary(Catalog(small_db))
    scan_ids = [s["scan_id"] for s in Catalog(small_db).scans()]
    assert summary["scans"] == len(scan_ids) >= 1
    made = summary["stages"]["make-db"]
    assert sum(made["counts"].values()) == len(scan_ids) and made["counts"].get("failed", 0) == 0
    png = picture_scans_and_fits(small_db, tmp_path, scan_ids[:2], size=96)
    import cv2

    img = cv2.imread(str(png))
    assert img.shape == (96, 96 * 6, 3)  # two scans, three tiles each (scan, fit, fit with the scan texture)
    scan_tile = img[:, :96]
    # the scan is drawn (not a blank tile), and in colour (textured: channels differ)
    assert (scan_tile < 250).any(axis=2).mean() > 0.1
    assert np.abs(scan_tile.astype(int)[..., 2] - scan_tile[..., 0]).max() > 30
