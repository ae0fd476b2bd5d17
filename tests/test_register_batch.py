"""`facefit register DB` (batch registration into DB/fits, catalog rows, resume, failures, Dask) and the
measures of tools/bench_register.py (similarity, fold-overs, surface distance, landmark errors).

The database is made by the toolkit itself: `facefit make-db --out DB --n 3 --resolution low`.
"""
from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from facefit.mesh import Mesh, apply_transform

REPO = Path(__file__).resolve().parents[1]


def load_bench():
    spec = importlib.util.spec_from_file_location("bench_register", REPO / "tools" / "bench_register.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def random_similarity(rng, scale=1.3) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    T = np.eye(4)
    T[:3, :3] = scale * q
    T[:3, 3] = rng.normal(scale=100.0, size=3)
    return T


# ------------------------------------------------------------------------------------------
# bench measures (fast, no database)
def test_similarity_transform_recovers_a_similarity():
    """The benchmark's similarity is facefit.mesh.procrustes with scale; weights leave out bad pairs."""
    from facefit.mesh import procrustes

    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3)) * 40
    T = random_similarity(rng)
    got = procrustes(src, apply_transform(T, src), scale=True)
    assert np.allclose(got, T, atol=1e-8)
    dst = apply_transform(T, src)
    dst[:5] += 30.0  # five wrong pairs, weighted out
    w = np.r_[np.zeros(5), np.ones(45)]
    assert np.allclose(procrustes(src, dst, scale=True, weights=w), T, atol=1e-8)


def test_fold_overs_flag_swapped_triangles_only():
    from facefit.generic import load_generic_head

    bench = load_bench()
    head = load_generic_head()
    T = random_similarity(np.random.default_rng(2), scale=0.8)
    moved = apply_transform(T, head.vertices)
    assert bench.fold_over_faces(moved, head.vertices, head.faces).sum() == 0
    # swapping the positions of an edge's two ends turns the two triangles on that edge inside out
    a, b = head.faces[100, 0], head.faces[100, 1]
    swapped = moved.copy()
    swapped[[a, b]] = swapped[[b, a]]
    folded = bench.fold_over_faces(swapped, head.vertices, head.faces)
    on_edge = np.isin(head.faces, [a, b]).sum(1) == 2
    assert folded[on_edge].all()
    assert 2 <= folded.sum() <= 12  # only the neighbourhood of the edge
    # a triangle collapsed to a point is folded flat
    collapsed = moved.copy()
    collapsed[head.faces[500]] = collapsed[head.faces[500, 0]]
    assert bench.fold_over_faces(collapsed, head.vertices, head.faces)[500]


def test_surface_distance_and_coverage_on_a_plane():
    bench = load_bench()
    # a 100 x 100 mm square in z = 0 (two triangles)
    plane = Mesh(np.array([[0, 0, 0], [100, 0, 0], [100, 100, 0], [0, 100, 0.0]]), np.array([[0, 1, 2], [0, 2, 3]]))
    pts = np.array([[50, 50, 3.0], [20, 70, -1.5], [150, 50, 0.0]])
    d = bench.surface_distance(pts, plane.vertices, plane.faces)
    assert np.allclose(d, [3.0, 1.5, 50.0], atol=1e-4)
    assert bench.covered_vertices(pts, plane, 2.0).tolist() == [False, True, False]


def test_landmark_errors_and_missing_truth():
    from facefit.errors import FacefitError

    bench = load_bench()
    truth = {"prn": np.zeros(3), "sn": np.array([0, -10.0, 0])}
    pred = {"prn": np.array([3.0, 4.0, 0]), "sn": np.array([0, -10.0, 1])}
    assert bench.landmark_errors(pred, truth, ["prn", "sn"]) == pytest.approx({"prn": 5.0, "sn": 1.0})
    with pytest.raises(FacefitError, match="truth landmarks lack"):
        bench.landmark_errors(pred, truth, ["prn", "gn"])


# ------------------------------------------------------------------------------------------
# batch registration on a tiny database
@pytest.fixture(scope="module")
def tiny_db(tmp_path_factory) -> Path:
    from facefit.cli import main

    db = tmp_path_factory.mktemp("regdb") / "db"
    assert main(["make-db", "--out", str(db), "--n", "3", "--resolution", "low", "--workers", "1"]) == 0
    return db


def _copy_db(src: Path, dst: Path, with_truth: bool = False) -> Path:
    # the register stage must never need DB/truth: the copies leave it out
    shutil.copytree(src, dst, ignore=None if with_truth else shutil.ignore_patterns("truth"))
    return dst


def test_register_writes_fits_records_failures_and_resumes(tiny_db, tmp_path, capsys):
    from facefit.cli import main
    from facefit.pipeline.catalog import Catalog

    db = _copy_db(tiny_db, tmp_path / "db")
    assert not (db / "truth").exists()
    scans = Catalog(db).scans()
    assert len(scans) == 3
    bad = scans[1]["scan_id"]
    (db / scans[1]["path"]).write_text("v 1 2\nf garbage\n")  # a corrupted scan file

    rc = main(["register", str(db), "--workers", "2"])
    out = capsys.readouterr().out
    assert rc == 1  # one scan failed
    assert "2 fitted" in out and "1 failed" in out and bad in out
    cat = Catalog(db)
    for s in scans:
        row = cat.latest("register", s["scan_id"])
        assert row is not None
        fit_dir = db / "fits" / s["scan_id"]
        if s["scan_id"] == bad:
            assert row["status"] == "failed" and row["error"]
            assert not (fit_dir / ".key").exists()
        else:
            assert row["status"] == "ok" and row["error"] is None and row["seconds"] > 0
            assert row["artifact"] == f"fits/{s['scan_id']}"
            # fit quality is tested in test_register.py; here: the recorded metrics are those of the saved fit
            z = np.load(fit_dir / "fit.npz")
            assert row["metrics"]["bound_fraction"] == pytest.approx(z["bound"].mean())
            assert row["metrics"]["n_vertices"] == len(z["vertices"])
            assert "step_seconds" in row["metrics"] and "confidence" in row["metrics"]
            for name in ("fit.ply", "fit.npz", "report.json", "landmarks.json", ".key"):
                assert (fit_dir / name).is_file(), name
            assert z["vertices"].shape == z["head_frame_vertices"].shape
            assert np.isfinite(z["vertices"]).all()
            assert (fit_dir / ".key").read_text().strip() == row["key"]

    # a rerun skips the finished fits (cached, same key), retries the failed one
    mtime = {s["scan_id"]: (db / "fits" / s["scan_id"] / "fit.npz").stat().st_mtime_ns
             for s in scans if s["scan_id"] != bad}
    rc = main(["register", str(db), "--workers", "2"])
    out = capsys.readouterr().out
    assert rc == 1 and "2 already done" in out and "1 failed" in out
    for sid, t in mtime.items():
        assert (db / "fits" / sid / "fit.npz").stat().st_mtime_ns == t
        row = Catalog(db).latest("register", sid)
        assert row["status"] == "cached" and "bound_fraction" in row["metrics"]
    assert Catalog(db).latest("register", bad)["status"] == "failed"
    assert len(Catalog(db).results("register")) == 6

    # `status --fits` shows each fit's confidence, the failed scan with its error
    assert main(["status", str(db), "--fits"]) == 0
    lines = {ln.split("\t")[0]: ln for ln in capsys.readouterr().out.splitlines()}
    assert set(lines) == {s["scan_id"] for s in scans}
    assert "failed" in lines[bad] and "confidence -" in lines[bad]
    for s in scans:
        if s["scan_id"] != bad:
            conf = Catalog(db).latest("register", s["scan_id"])["metrics"]["confidence"]
            assert f"confidence {conf:.2f}" in lines[s["scan_id"]]
    assert main(["status", str(db)]) == 0
    assert "fit confidence:" in capsys.readouterr().out


def test_plan_uses_landmarks_beside_the_scan_and_rekeys(tiny_db, tmp_path):
    from facefit.config import load_config
    from facefit.register.batch import plan_jobs

    db = _copy_db(tiny_db, tmp_path / "db", with_truth=True)
    cfg = load_config()
    jobs = plan_jobs(db, cfg)
    assert len(jobs) == 3 and all(j.payload["landmarks_path"] is None for j in jobs)
    assert [j.artifact_dir for j in jobs] == [db / "fits" / j.scan_id for j in jobs]
    sid = jobs[0].scan_id
    # a user's own points beside the scan are used (here: copied from the truth, as a user might click them)
    truth = json.loads((db / "truth" / sid / "landmarks.json").read_text())
    lm = Path(jobs[0].payload["scan_path"]).parent / "landmarks.json"
    lm.write_text(json.dumps(truth))
    jobs2 = plan_jobs(db, cfg)
    assert jobs2[0].scan_id == sid and jobs2[0].payload["landmarks_path"] == str(lm)
    assert jobs2[0].key != jobs[0].key  # new input, new key
    assert [j.key for j in jobs2[1:]] == [j.key for j in jobs[1:]]
    # another method or configuration makes other keys
    assert plan_jobs(db, cfg, method="paper")[1].key != jobs2[1].key


def test_register_bad_database_is_a_clear_error(tmp_path, capsys):
    from facefit.cli import main

    assert main(["register", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert "not found" in err and "make-db" in err


def test_register_on_a_dask_cluster(tiny_db, tmp_path):
    distributed = pytest.importorskip("distributed")
    from facefit.pipeline.catalog import Catalog
    from facefit.register.batch import register_database

    db = _copy_db(tiny_db, tmp_path / "db")
    sid = Catalog(db).scans()[0]["scan_id"]
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, host="127.0.0.1",
                                  protocol="tcp", dashboard_address=None) as cluster:
        summary = register_database(db, dask_scheduler=cluster.scheduler_address, scan_ids=[sid])
    assert [r.status for r in summary.records] == ["ok"], summary.records
    row = Catalog(db).latest("register", sid)
    assert row["status"] == "ok" and (db / "fits" / sid / ".key").read_text().strip() == row["key"]


def test_bench_scores_the_truth_as_perfect_and_a_shifted_fit_by_the_shift(tiny_db, monkeypatch):
    from facefit.io import read_scan
    from facefit.pipeline.catalog import Catalog

    bench = load_bench()
    sid = Catalog(tiny_db).scans()[0]["scan_id"]
    truth_head = read_scan(tiny_db / "truth" / sid / "head.ply", units="mm")[0].vertices
    shift = np.zeros(3)

    def fake_fit(scan, landmarks, method):  # stands in for fit_scan: the truth itself, moved by `shift`
        return truth_head + shift, {"rbf_warp": 0.1}, 0.2

    monkeypatch.setattr(bench, "_fit_facefit", fake_fit)
    task = {"db": str(tiny_db), "scan_id": sid, "scan_path": str(tiny_db / "scans" / sid / "scan.obj"),
            "methods": ["facefit"], "modes": ["given"]}
    run = bench.bench_scan(task)["runs"]["facefit (given)"]
    assert run["error"] is None and len(run["landmark_errors"]) == 38
    # files store the truth to about 1e-4 mm; the truth prn is Farkas' pronasale, not the generic's vertex
    from facefit.generic import load_generic_head
    from facefit.io import read_landmarks

    errors = run["landmark_errors"]
    assert max(e for n, e in errors.items() if n != "prn") < 1e-3
    prn_truth = np.asarray(read_landmarks(tiny_db / "truth" / sid / "landmarks.json")[0]["prn"])
    prn_vertex = truth_head[load_generic_head().points("landmarks")["prn"]]
    assert errors["prn"] == pytest.approx(np.linalg.norm(prn_vertex - prn_truth), abs=1e-3)
    assert run["dense_face"]["p95"] < 1e-3 and run["dense_head"]["max"] < 1e-3
    assert run["scan_to_fit"]["median"] < 1.0  # the scan samples the truth surface (plus scanner noise)
    shift[:] = [0.0, 3.0, 4.0]
    run = bench.bench_scan(task)["runs"]["facefit (given)"]
    shifted = [e for n, e in run["landmark_errors"].items() if n != "prn"]
    assert shifted == pytest.approx([5.0] * len(shifted), abs=1e-3)
    assert run["landmark_errors"]["prn"] == pytest.approx(np.linalg.norm(prn_vertex + shift - prn_truth), abs=1e-3)
    assert run["dense_face"]["mean"] == pytest.approx(5.0, abs=1e-3)
    assert run["fold_overs"] == bench.bench_scan(task)["truth_fold_overs"]  # a translation folds nothing new
    assert not run["failed"]


def test_kill_9_during_register_then_the_rerun_resumes(small_db, tmp_path):
    """A `kill -9` of a running `facefit register`: the catalog stays intact, the killed run's claim
    and half-written fit folder do not block the rerun, which fits only what is not complete."""
    import os
    import signal
    import sqlite3
    import subprocess
    import sys
    import time

    from facefit.pipeline.catalog import Catalog

    db = _copy_db(small_db, tmp_path / "db")
    scans = [s["scan_id"] for s in Catalog(db).scans()]
    proc = subprocess.Popen([sys.executable, "-m", "facefit.cli", "register", str(db), "--workers", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not Catalog(db).results("register", "ok"):
            time.sleep(0.2)  # until the first fit is recorded: the second is under way
        assert Catalog(db).results("register", "ok"), "no fit was recorded in time"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    with sqlite3.connect(db / "catalog.sqlite") as con:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    done_before = {r["scan_id"] for r in Catalog(db).results("register", "ok")}
    assert 1 <= len(done_before) < len(scans)
    from facefit.register.batch import register_database

    summary = register_database(db, workers=1)
    status = {r.scan_id: r.status for r in summary.records}
    assert all(status[s] == "cached" for s in done_before)
    assert sorted(s for s, st in status.items() if st == "ok") == sorted(set(scans) - done_before)
    assert Catalog(db).claims() == []
    assert not [p.name for p in (db / "fits").iterdir() if ".tmp." in p.name]


def test_fit_key_covers_the_texture_section_only_when_the_hair_test_reads_it():
    import copy

    from facefit.config import config_hash, load_config
    from facefit.register.batch import fit_config

    cfg = load_config()
    other = copy.deepcopy(cfg)
    other["texture"]["eta"] = 1.5
    assert config_hash(fit_config(cfg)) == config_hash(fit_config(other))  # hair test off: not read
    for c in (cfg, other):
        c["register"]["local"]["hair_from_colour"] = True
    assert config_hash(fit_config(cfg)) != config_hash(fit_config(other))
