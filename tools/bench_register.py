#!/usr/bin/env python
"""Registration benchmark: facefit, the paper's method and trimesh's nricp_amberg against ground truth.

On the simulated database (made with `facefit make-db` unless --db is given), every scan is fitted
by each method twice: with the ground-truth feature points given (the 83 feature points of
DB/truth/<id>/landmarks.json) and fully automatically. Reported per method and mode:

* landmark error (mm) per Farkas landmark: the fit's landmark vertex vs the truth landmark;
* dense correspondence error: fitted vertex i vs truth head vertex i, over the face (truth vertices
  the scan covers) and over the whole head (mean, p95);
* scan-to-fit surface distance over the scanned region of the head (scan points near the truth head;
  median, p95), Open3D RaycastingScene;
* fold-overs: triangles whose normal flips against the generic head's (after the best similarity);
* failures (exceptions, non-finite output, mean landmark error above a threshold) and timings.

    python tools/bench_register.py --n 4 --resolution low
    python tools/bench_register.py --db DB --methods facefit paper nricp --out docs/registration_benchmark.md

The peer (trimesh.registration.nricp_amberg) starts from the same generic head, aligned by a
similarity from the same landmarks; in automatic mode it gets facefit's automatic feature points.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from facefit.config import load_config  # noqa: E402
from facefit.errors import FacefitError, check  # noqa: E402
from facefit.mesh import Mesh, apply_transform, face_normals, procrustes  # noqa: E402
from facefit.register.config import METHODS as FIT_METHODS  # noqa: E402

METHODS = (*FIT_METHODS, "nricp")  # fit_scan's methods and the peer
MODES = ("given", "auto")  # report order
PAPER_TIMINGS = "RBF + warp 2 s, local deformation 14 s (140k points), on a 2.4 GHz Pentium 4"


# ------------------------------------------------------------------------------------------
# measures (arrays in, arrays out)
def landmark_errors(predicted: dict, truth: dict, names: list[str]) -> dict[str, float]:
    """{name: Euclidean distance (mm)} between predicted[name] (3,) and truth[name] (3,)."""
    missing = [n for n in names if n not in truth]
    check(not missing, f"truth landmarks lack {missing[:5]}: regenerate the database with facefit make-db")
    return {n: float(np.linalg.norm(np.asarray(predicted[n]) - np.asarray(truth[n]))) for n in names}


def correspondence_errors(fit_vertices: np.ndarray, truth_vertices: np.ndarray) -> np.ndarray:
    """(n,) distance (mm) from fitted vertex i (n, 3) to truth vertex i (n, 3)."""
    check(fit_vertices.shape == truth_vertices.shape,
          f"fit has {fit_vertices.shape} vertices but truth {truth_vertices.shape}: both must be in the generic topology")
    return np.linalg.norm(fit_vertices - truth_vertices, axis=1)


def surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(k,) unsigned distance from points (k, 3) to the triangle surface (vertices (n, 3), faces (m, 3))."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32))
    return scene.compute_distance(o3d.core.Tensor(np.ascontiguousarray(points, np.float32))).numpy().astype(np.float64)


def covered_vertices(truth_vertices: np.ndarray, scan: Mesh, max_distance: float) -> np.ndarray:
    """(n,) bool: truth head vertices within max_distance of the scan surface (the scanned face)."""
    if scan.is_point_cloud:
        from scipy.spatial import cKDTree

        d = cKDTree(scan.vertices).query(truth_vertices)[0]
    else:
        d = surface_distance(truth_vertices, scan.vertices, scan.faces)
    return d <= max_distance


def fold_over_faces(fit_vertices: np.ndarray, generic_vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) bool: triangles of the fit whose normal points against the generic head's normal once the
    generic head is brought onto the fit by the best similarity (collapsed triangles count too)."""
    T = procrustes(generic_vertices, fit_vertices, scale=True)
    ref = face_normals(apply_transform(T, generic_vertices), faces)
    got = face_normals(fit_vertices, faces, unit=False)
    area2 = np.linalg.norm(got, axis=1)
    ref_area2 = np.linalg.norm(face_normals(apply_transform(T, generic_vertices), faces, unit=False), axis=1)
    # a triangle shrunk to under 1e-6 of its generic area has no meaningful orientation: it is folded flat
    collapsed = area2 <= 1e-6 * np.maximum(ref_area2, 1e-300)
    return ((got * ref).sum(1) < 0) | collapsed


def summarize(values: np.ndarray) -> dict:
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if not len(values):
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"mean": float(values.mean()), "median": float(np.median(values)),
            "p95": float(np.percentile(values, 95)), "max": float(values.max())}


# ------------------------------------------------------------------------------------------
# the peer
def nricp_peer(template: Mesh, scan: Mesh, landmark_vertices: np.ndarray, landmark_positions: np.ndarray,
               cfg: dict) -> tuple[np.ndarray, dict]:
    """trimesh.registration.nricp_amberg from the template (generic head) to the scan.

    landmark_vertices (k,) int template vertex indices; landmark_positions (k, 3) their places on the
    scan (scan frame, mm). The template is first brought onto the landmarks by a similarity (nricp
    has no rigid step); the landmarks stay in every step of the stiffness schedule. Returns
    ((n, 3) fitted vertices in the scan frame, {"similarity": s, "nricp": s}).
    """
    import trimesh
    from trimesh.registration import nricp_amberg

    landmark_vertices = np.asarray(landmark_vertices, np.int64)
    landmark_positions = np.asarray(landmark_positions, np.float64).reshape(-1, 3)
    check(len(landmark_vertices) == len(landmark_positions) and len(landmark_vertices) >= 3,
          "the peer needs at least 3 landmarks with positions: give the feature points")
    t0 = time.perf_counter()
    T = procrustes(template.vertices[landmark_vertices], landmark_positions, scale=True)
    aligned = trimesh.Trimesh(apply_transform(T, template.vertices), template.faces, process=False)
    target = (trimesh.PointCloud(scan.vertices) if scan.is_point_cloud
              else trimesh.Trimesh(scan.vertices, scan.faces, process=False))
    t1 = time.perf_counter()
    # nricp works in the template's unit box (centred, divided by its bounding-box diagonal)
    threshold = float(cfg["peer_distance_mm"]) / float(aligned.scale)
    steps = [list(map(float, s[:3])) + [int(s[3])] for s in cfg["peer_steps"]]
    out = nricp_amberg(aligned, target, source_landmarks=landmark_vertices, target_positions=landmark_positions,
                       steps=steps, eps=float(cfg["peer_eps"]), distance_threshold=threshold,
                       use_faces=bool(cfg["peer_use_faces"]) and not scan.is_point_cloud)
    t2 = time.perf_counter()
    return np.asarray(out, np.float64), {"similarity": t1 - t0, "nricp": t2 - t1}


# ------------------------------------------------------------------------------------------
# one scan, every method
def _read_truth(db: Path, scan_id: str) -> dict:
    from facefit.io import read_landmarks, read_scan

    tdir = db / "truth" / scan_id
    head, _ = read_scan(tdir / "head.ply", units="mm")
    lms, units = read_landmarks(tdir / "landmarks.json")
    check(units == "mm", f"{tdir / 'landmarks.json'} is in {units}: the simulated truth must be in mm")
    pose = json.loads((tdir / "pose.json").read_text())["scan_from_subject"]
    return {"head": head.vertices, "landmarks": {k: np.asarray(v, np.float64) for k, v in lms.items()},
            "scan_from_subject": np.asarray(pose, np.float64)}


def _fit_facefit(scan, landmarks, method):
    from facefit.register.fit import fit_scan

    t0 = time.perf_counter()
    res = fit_scan(scan, landmarks=landmarks, method=method)
    total = time.perf_counter() - t0
    report = dict(getattr(res, "report", None) or {})
    timings = {k: float(v) for k, v in (report.get("seconds") or {}).items()
               if isinstance(v, (int, float)) and k != "total"}
    return np.asarray(res.vertices, np.float64), timings, total


def bench_scan(task: dict) -> dict:
    """Fit one scan with every requested method and mode and measure each fit against the truth.

    task: db, scan_id, scan_path, methods, modes, keep_vertices (bool). Returns {scan_id, n_scan_vertices,
    runs: {label: {...measures...}}}; a method's exception is kept as its error, never raised."""
    from facefit.generic import load_generic_head
    from facefit.io import read_scan

    cfg = load_config()["bench_register"]
    db = Path(task["db"])
    head = load_generic_head()
    faces = head.faces
    fp = head.points("feature_points")
    lm = head.points("landmarks")
    fp_names, lm_names = list(fp), list(lm)
    fp_idx = np.array([fp[n] for n in fp_names])
    lm_idx = np.array([lm[n] for n in lm_names])

    scan, _ = read_scan(task["scan_path"], units="mm")
    truth = _read_truth(db, task["scan_id"])
    # the truth feature points a user could click on this scan (the scanner misses some)
    fp_truth = np.array([truth["landmarks"][n] for n in fp_names])
    on_scan = covered_vertices(fp_truth, scan, float(cfg["given_max_off_mm"]))
    given = {n: fp_truth[j] for j, n in enumerate(fp_names) if on_scan[j]}
    face = covered_vertices(truth["head"], scan, float(cfg["coverage_mm"]))
    # the scan points on the head (not the shoulders below the generic head's neck cut)
    scanned_head = surface_distance(scan.vertices, truth["head"], faces) <= float(cfg["coverage_mm"])
    truth_folded = fold_over_faces(truth["head"], head.vertices, faces)
    out = {"scan_id": task["scan_id"], "n_scan_vertices": int(scan.n_vertices), "face_vertices": int(face.sum()),
           "given_points": len(given),
           "scan_from_subject": truth["scan_from_subject"].tolist(), "runs": {},
           # the truth itself against the generic head: the floor for fold-overs (targets fold a few)
           "truth_fold_overs": int(truth_folded.sum())}

    auto_feature_points = None
    order = [(m, mode) for mode in ("auto", "given") for m in ("facefit", "paper", "nricp")]
    for method, mode in order:
        if method not in task["methods"] or mode not in task["modes"]:
            continue
        label = f"{method} ({mode})"
        run = {"method": method, "mode": mode, "error": None}
        try:
            if method == "nricp":
                if mode == "given":
                    use = np.array([n in given for n in fp_names])
                    positions = np.array([given[n] for n in fp_names if n in given])
                else:
                    check(auto_feature_points is not None,
                          "nricp (auto) uses facefit's automatic feature points: the facefit (auto) fit failed")
                    use, positions = np.ones(len(fp_names), bool), auto_feature_points
                t0 = time.perf_counter()
                verts, timings = nricp_peer(head.mesh, scan, fp_idx[use], positions, cfg)
                total = time.perf_counter() - t0
            else:
                verts, timings, total = _fit_facefit(scan, given if mode == "given" else None, method)
                if method == "facefit" and mode == "auto":
                    auto_feature_points = verts[fp_idx]
            check(verts.shape == head.vertices.shape and np.isfinite(verts).all(),
                  f"{label} returned {verts.shape} vertices with non-finite values: a broken fit")
        except Exception as exc:  # a method's failure is a result
            run["error"] = f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}"
            out["runs"][label] = run
            print(f"bench: {task['scan_id']} {label}: {run['error']}", file=sys.stderr, flush=True)
            continue
        print(f"bench: {task['scan_id']} {label}: {total:.1f} s", file=sys.stderr, flush=True)
        lerr = landmark_errors({n: verts[i] for n, i in zip(lm_names, lm_idx)}, truth["landmarks"], lm_names)
        dense = correspondence_errors(verts, truth["head"])
        s2f = surface_distance(scan.vertices[scanned_head], verts, faces)
        folded = fold_over_faces(verts, head.vertices, faces)
        run.update({
            "seconds": total, "timings": timings, "landmark_errors": lerr,
            "landmark_mean": float(np.mean(list(lerr.values()))),
            "dense_face": summarize(dense[face]), "dense_head": summarize(dense),
            "scan_to_fit": summarize(s2f), "fold_overs": int(folded.sum()),
            # the fit's own folds: flipped triangles the subject does not have (its eyelid folds excluded)
            "new_fold_overs": int((folded & ~truth_folded).sum()),
        })
        run["failed"] = bool(run["landmark_mean"] > float(cfg["failure_landmark_mm"]))
        if task.get("keep_vertices"):
            run["vertices"] = verts.tolist()
            run["folded"] = np.nonzero(folded)[0].tolist()
        out["runs"][label] = run
    return out


# ------------------------------------------------------------------------------------------
# tables and pictures
def _fmt(x, digits=2):
    return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{digits}f}"


def aggregate(results: list[dict]) -> dict:
    """{label: pooled measures over scans} from bench_scan outputs."""
    labels = []
    for r in results:
        for label in r["runs"]:
            if label not in labels:
                labels.append(label)
    rank = {f"{m} ({mode})": (MODES.index(mode), METHODS.index(m)) for m in METHODS for mode in MODES}
    labels.sort(key=lambda lb: rank.get(lb, (9, 9)))
    agg = {}
    for label in labels:
        runs = [r["runs"][label] for r in results if label in r["runs"]]
        # accuracy is averaged over the fits that did not fail; the failures are counted apart
        good = [u for u in runs if u["error"] is None and not u.get("failed")]
        a = {"n": len(runs), "errors": [u["error"] for u in runs if u["error"]],
             "failures": sum(1 for u in runs if u["error"] or u.get("failed"))}
        if good:
            names = list(good[0]["landmark_errors"])
            per = np.array([[u["landmark_errors"][n] for n in names] for u in good])
            a["landmarks"] = {n: (float(per[:, j].mean()), float(per[:, j].max())) for j, n in enumerate(names)}
            a["landmark_mean"] = float(per.mean())
            a["landmark_max"] = float(per.max())
            for key in ("dense_face", "dense_head", "scan_to_fit"):
                a[key] = {s: float(np.mean([u[key][s] for u in good])) for s in ("mean", "median", "p95")}
            a["fold_overs"] = float(np.mean([u["fold_overs"] for u in good]))
            a["new_fold_overs"] = float(np.mean([u.get("new_fold_overs", np.nan) for u in good]))
            a["seconds"] = float(np.mean([u["seconds"] for u in good]))
            steps = sorted({k for u in good for k in u["timings"]})
            a["timings"] = {k: float(np.mean([u["timings"].get(k, 0.0) for u in good])) for k in steps}
        agg[label] = a
    return agg


def markdown_report(agg: dict, results: list[dict], command: str, meta: dict) -> str:
    """The benchmark as markdown: summary table, per-landmark table, timings, errors."""
    lines = ["# Registration benchmark", "",
             f"Made by `{command}` ({meta['when']}, {meta['machine']}).", "",
             f"Database: {meta['n_scans']} simulated scans ({meta['db']}), "
             f"{meta['scan_vertices']:.0f} scan vertices on average; the generic head has {meta['head_vertices']} vertices "
             f"and {meta['head_faces']} triangles. All distances in mm, averaged over scans "
             "(landmark max: the worst over all scans), over the fits that did not fail (see *failed*).", "",
             f"* **given**: the ground-truth feature points that lie on the scan (within {meta['given_mm']} mm of its "
             f"surface; {meta['given_points']:.0f} of 83 on average, the scanner misses some) are passed to the fit; "
             "**auto**: no points are given "
             "(facefit finds its own; the paper's method and nricp get facefit's automatic feature points where they "
             "need points).",
             "* **face**: the truth vertices within "
             f"{meta['coverage_mm']} mm of the scan (what the scanner saw); **head**: every vertex, the unseen back of "
             "the head included, where any method can only guess.",
             "* **scan-to-fit**: distance from the scan points on the head (within "
             f"{meta['coverage_mm']} mm of the truth head, so not the shoulders) to the fitted surface.",
             "* **fold-overs**: triangles whose normal flips against the generic head's after the best similarity "
             "(or collapse to nothing). Read the distances together with them: a method that drags every vertex "
             "to its closest scan point gets small surface distances and a folded, unusable mesh. "
             "**not in truth**: of those, the triangles the subject itself does not have flipped "
             "(MakeHuman's eyelid targets fold a few triangles of every subject).",
             f"* **failed**: an exception, a broken mesh, or a mean landmark error over {meta['failure_mm']} mm.",
             f"* Paper's own timings: {PAPER_TIMINGS}.", "",
             "| method | landmarks mean / max | dense face mean / p95 | dense head mean / p95 | "
             "scan-to-fit median / p95 | fold-overs | not in truth | failed | s / scan |",
             "|---|---|---|---|---|---|---|---|---|",
             f"| truth | 0 | 0 | 0 | – | {np.mean([r['truth_fold_overs'] for r in results]):.0f} | 0 | – | – |"]
    for label, a in agg.items():
        if "landmarks" not in a:
            lines.append(f"| {label} | – | – | – | – | – | – | {a['failures']}/{a['n']} | – |")
            continue
        lines.append(
            f"| {label} | {_fmt(a['landmark_mean'])} / {_fmt(a['landmark_max'])} | "
            f"{_fmt(a['dense_face']['mean'])} / {_fmt(a['dense_face']['p95'])} | "
            f"{_fmt(a['dense_head']['mean'])} / {_fmt(a['dense_head']['p95'])} | "
            f"{_fmt(a['scan_to_fit']['median'])} / {_fmt(a['scan_to_fit']['p95'])} | "
            f"{a['fold_overs']:.0f} | {_fmt(a['new_fold_overs'], 1)} | {a['failures']}/{a['n']} | {_fmt(a['seconds'], 1)} |")
    lines += reading_notes(agg, float(np.mean([r["truth_fold_overs"] for r in results])))
    lines += ["", "## Time per step (s, mean over scans)", "", "| method | steps | total |", "|---|---|---|"]
    for label, a in agg.items():
        if "timings" in a:
            steps = ", ".join(f"{k} {v:.2f}" for k, v in a["timings"].items()) or "–"
            lines.append(f"| {label} | {steps} | {_fmt(a['seconds'], 1)} |")
    with_lm = [lb for lb, a in agg.items() if "landmarks" in a]
    if with_lm:
        names = list(agg[with_lm[0]]["landmarks"])
        lines += ["", "## Landmark error per name (mm, mean / max over scans)", "",
                  "| landmark | " + " | ".join(with_lm) + " |", "|---|" + "---|" * len(with_lm)]
        for n in names:
            cells = [f"{agg[lb]['landmarks'][n][0]:.1f} / {agg[lb]['landmarks'][n][1]:.1f}" for lb in with_lm]
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
    errs = [(lb, e) for lb, a in agg.items() for e in a["errors"]]
    if errs:
        lines += ["", "## Errors", ""] + [f"* {lb}: {e}" for lb, e in errs]
    lines += ["", "![fits of each method, fold-over triangles in red](figures/fit_compare.png)", "",
              "The first scan and each method's fit (rows: front, three-quarter, back), fold-over triangles in red. "
              "Most of the closest-point step's fold-overs are triangles collapsed onto the scan (several vertices "
              "taking the same closest point, at the scan's borders and holes): they have no area left to show, "
              "so count them in the table rather than in the picture.", ""]
    return "\n".join(lines)


def reading_notes(agg: dict, truth_folds: float) -> list[str]:
    """Data-driven sentences under the table: the most accurate fit, and what the fold-overs say."""
    done = {lb: a for lb, a in agg.items() if "landmarks" in a}
    if not done:
        return []
    out = [""]
    best = min(done, key=lambda lb: done[lb]["dense_face"]["mean"])
    out.append(f"Lowest dense error over the face: **{best}** ({done[best]['dense_face']['mean']:.2f} mm mean, "
               f"{done[best]['fold_overs']:.0f} fold-overs; the truth itself has {truth_folds:.0f} against the generic head).")
    folds = max(done, key=lambda lb: done[lb]["fold_overs"])
    close = min(done, key=lambda lb: done[lb]["scan_to_fit"]["median"])
    out.append(f"Closest to the scan surface: **{close}** (median {done[close]['scan_to_fit']['median']:.2f} mm); "
               f"most fold-overs: **{folds}** ({done[folds]['fold_overs']:.0f} a scan).")
    return out


def console_table(agg: dict) -> str:
    rows = [f"{'method':18s} {'lm mean':>8s} {'lm max':>7s} {'face':>6s} {'f p95':>6s} {'head':>6s} {'s2f med':>8s} "
            f"{'s2f p95':>8s} {'folds':>6s} {'new':>5s} {'fail':>5s} {'s/scan':>7s}"]
    for label, a in agg.items():
        if "landmarks" not in a:
            rows.append(f"{label:18s} {'failed':>8s} {a['failures']}/{a['n']}")
            continue
        rows.append(f"{label:18s} {a['landmark_mean']:8.2f} {a['landmark_max']:7.2f} {a['dense_face']['mean']:6.2f} "
                    f"{a['dense_face']['p95']:6.2f} {a['dense_head']['mean']:6.2f} {a['scan_to_fit']['median']:8.2f} "
                    f"{a['scan_to_fit']['p95']:8.2f} {a['fold_overs']:6.0f} {a['new_fold_overs']:5.1f} {a['failures']:>3d}/{a['n']:<1d} "
                    f"{a['seconds']:7.1f}")
    return "\n".join(rows)


def compare_figure(result: dict, scan: Mesh, faces: np.ndarray, size: int = 320) -> np.ndarray:
    """A montage: the scan, then each method's fit shaded with fold-over triangles in red; front,
    three-quarter and back views (rows), all turned from the scan's pose into the head frame."""
    from facefit.render import montage, render

    to_head = np.linalg.inv(np.asarray(result["scan_from_subject"], np.float64))
    scan_h = scan.transformed(to_head)
    center = scan_h.vertices.mean(0)
    extent = 1.05 * float(np.ptp(scan_h.vertices[:, 1]))
    tiles, titles = [], []
    for view in ("front", "three_quarter", "back"):
        tiles.append(render(scan_h, view, (size, size), center=center, extent=extent))
        titles.append(f"scan {result['scan_id']}")
        for label, run in result["runs"].items():
            if "vertices" not in run:
                continue
            fit = Mesh(apply_transform(to_head, np.asarray(run["vertices"])), faces)
            colors = np.tile([0.78, 0.78, 0.78], (len(faces), 1))
            colors[run["folded"]] = [0.9, 0.1, 0.1]
            tiles.append(render(fit, view, (size, size), center=center, extent=extent, face_colors=colors))
            titles.append(f"{label}: {len(run['folded'])} folds")
    return montage(tiles, columns=len(tiles) // 3, titles=titles)


# ------------------------------------------------------------------------------------------
def portable_args(argv: list[str]) -> list[str]:
    """argv as the docs quote it: the --db value as DB, other paths outside the repository by their
    file name (a command in docs must run as written, on any machine)."""
    out, after_db = [], False
    for a in argv:
        p = Path(a)
        if after_db:
            a = "DB"
        elif p.is_absolute() and REPO not in p.resolve().parents:
            a = p.name
        out.append(a)
        after_db = a == "--db"
    return out


def make_database(db: Path, n: int, resolution: str) -> None:
    """`facefit make-db --out DB --n N --resolution R` (the synth stage's command)."""
    from facefit.cli import main as facefit_main

    rc = facefit_main(["make-db", "--out", str(db), "--n", str(n), "--resolution", resolution])
    check(rc == 0, f"facefit make-db failed (exit {rc}): run it by hand to see why")


def main(argv: list[str] | None = None) -> int:
    cfg = load_config()["bench_register"]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--db", type=Path, help="an existing simulated database (else one is made)")
    p.add_argument("--n", type=int, default=4, help="scans in the database to make (without --db)")
    p.add_argument("--resolution", choices=["full", "low"], default="low", help="scan resolution of the made database")
    p.add_argument("--make-db-dir", type=Path, help="where to make the database (default: a temporary folder)")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    p.add_argument("--limit", type=int, help="use only the first N scans of the catalog")
    p.add_argument("--workers", type=int, default=1, help="scans in parallel (timings are cleaner with 1)")
    p.add_argument("--out", type=Path, default=REPO / "docs" / "registration_benchmark.md")
    p.add_argument("--figure", type=Path, default=REPO / "docs" / "figures" / "fit_compare.png")
    p.add_argument("--json", type=Path, help="also write every per-scan measure as JSON")
    p.add_argument("--from-json", type=Path, help="re-render the report and figure from a --json file (no fitting)")
    args = p.parse_args(argv)
    command = "python tools/bench_register.py " + " ".join(shlex.quote(a) for a in portable_args(
        argv if argv is not None else sys.argv[1:]))

    from facefit.generic import load_generic_head
    from facefit.io import read_scan
    from facefit.pipeline.cache import atomic_write_json, atomic_write_text
    from facefit.pipeline.catalog import Catalog
    from facefit.pipeline.executors import run_batch
    from facefit.render import save_png

    if args.from_json:
        saved = json.loads(args.from_json.read_text())
        results, meta = saved["scans"], saved["meta"]
        agg = aggregate(results)
        print(console_table(agg))
        atomic_write_text(args.out, markdown_report(agg, results, saved["command"], meta))
        head = load_generic_head()
        first = results[0]
        if any("vertices" in r for r in first["runs"].values()):
            scan0, _ = read_scan(saved["figure_scan"], units="mm")
            save_png(args.figure, compare_figure(first, scan0, head.faces, int(cfg["figure_size"])))
        print(f"bench: wrote {args.out} from {args.from_json}")
        return 0

    tmp = None
    db = args.db
    if db is None:
        if args.make_db_dir:
            db = args.make_db_dir
        else:
            tmp = tempfile.TemporaryDirectory(prefix="facefit_bench_")
            db = Path(tmp.name) / "db"
        make_database(db, args.n, args.resolution)
    scans = Catalog(db).scans()
    check(len(scans) > 0, f"the catalog of {db} has no scans: make one with facefit make-db")
    if args.limit:
        scans = scans[: args.limit]
    tasks = [{"db": str(db), "scan_id": s["scan_id"], "scan_path": str(db / s["path"]), "methods": args.methods,
              "modes": args.modes, "keep_vertices": i == 0} for i, s in enumerate(scans)]
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    batch = run_batch(bench_scan, tasks, workers=args.workers, desc="bench")
    wall = time.perf_counter() - t0
    results = []
    for task, res, err in batch:
        if res is None:
            print(f"bench: scan {task['scan_id']} could not be benchmarked: {err}", file=sys.stderr)
        else:
            results.append(res)
    check(results, "no scan could be benchmarked: see the messages above")
    agg = aggregate(results)
    head = load_generic_head()
    # other jobs on the machine slow every timing: say how busy it was
    load = f"load average {load_start:.1f} at the start, {os.getloadavg()[0]:.1f} at the end"
    meta = {"when": time.strftime("%Y-%m-%d"), "machine": f"{os.cpu_count()} cores, workers={args.workers}, {load}",
            "n_scans": len(results), "db": "made by make-db, " + args.resolution if args.db is None else "DB",
            "scan_vertices": float(np.mean([r["n_scan_vertices"] for r in results])),
            "head_vertices": head.n_vertices, "head_faces": len(head.faces), "coverage_mm": cfg["coverage_mm"],
            "given_mm": cfg["given_max_off_mm"], "given_points": float(np.mean([r["given_points"] for r in results])),
            "failure_mm": cfg["failure_landmark_mm"]}
    print(console_table(agg))
    print(f"{'truth':18s} fold-overs {np.mean([r['truth_fold_overs'] for r in results]):.0f} (the floor)")
    print(f"bench: {len(results)} scans in {wall:.0f} s")
    atomic_write_text(args.out, markdown_report(agg, results, command, meta))
    print(f"bench: wrote {args.out}")
    first = results[0]
    scan0, _ = read_scan(tasks[0]["scan_path"], units="mm")
    if any("vertices" in r for r in first["runs"].values()):
        save_png(args.figure, compare_figure(first, scan0, head.faces, int(cfg["figure_size"])))
        print(f"bench: wrote {args.figure}")
    if args.json:
        # the first scan keeps its fitted vertices, so that --from-json can redraw the figure
        if tmp is None:
            figure_scan = tasks[0]["scan_path"]
        else:
            figure_scan = str(args.json.with_suffix(".scan.obj"))
            from facefit.io import write_mesh

            write_mesh(figure_scan, scan0)
        atomic_write_json(args.json, {"command": command, "meta": meta, "aggregate": agg, "scans": results,
                                      "figure_scan": figure_scan})
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except FacefitError as exc:
        print(f"bench_register: error: {exc}", file=sys.stderr)
        sys.exit(2)
