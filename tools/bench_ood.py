#!/usr/bin/env python
"""Registration on faces the shape prior has not seen: in-distribution and out-of-distribution side by side.

Two simulated databases of the same subjects' draws (same seed, same poses and scanner):

* in-distribution ("ID"): population and shape prior from all of MakeHuman's targets (the default);
* out-of-distribution ("OOD"): the population from half b of the targets (makehuman.split_targets,
  per folder by slider) plus smooth free-form variation with peaks of 3-8 mm ([synth]
  free_form_amplitude_mm), the shape prior from half a only ([register.prior] targets_half = "a").

Every scan is fitted automatically and with 8 given points (en, ex, prn, sn, ch: the truth plus
isotropic noise of --given-noise-mm RMS, snapped to the scan surface: a measurement, not the truth).
Printed per landmark: the mean error and the bias (mean signed error in the head frame: x the
subject's left, y up, z forward), the crisp-10 mean (en, ex, prn, sn, ch, ls, li), ls/li/se/gn with
given points, fold-overs against the generic head, and the triangles flipped against the TRUE
surface (truth/<id>/head.ply, same topology), by region. With --james, the real scan
(menpo3d's james: OBJ + JPG + 68-point markup) fitted automatically and with 8 markup points, its
fitted landmarks compared with the markup points that share their definition (MARKUP_MATCH).

    python tools/bench_ood.py --work /tmp/ood --n 24 --james ../shared/real-scans/james \\
        --out docs/registration_ood.md --json /tmp/ood/ood.json

The databases are made once under --work (`facefit make-db`) and reused.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from facefit.errors import check  # noqa: E402
from facefit.io.markup import MARKUP_MATCH, markup_landmarks  # noqa: E402,F401

GIVEN_NAMES = ("en_l", "en_r", "ex_l", "ex_r", "prn", "sn", "ch_l", "ch_r")
CRISP = ("en_l", "en_r", "ex_l", "ex_r", "prn", "sn", "ch_l", "ch_r", "ls", "li")
NOT_GIVEN = ("ls", "li", "se", "gn")
MODES = ("auto", "given")
SETS = ("id", "ood")
OOD_CONFIG = """# the out-of-distribution benchmark (tools/bench_ood.py): population from half b, prior from half a
[synth]
targets_half = "b"
targets_split_seed = {seed}
free_form_amplitude_mm = [3.0, 8.0]

[register.prior]
targets_half = "a"
targets_split_seed = {seed}
"""



# ------------------------------------------------------------------------------------------
# measures (arrays in, arrays out)
def head_frame_errors(predicted: np.ndarray, truth: np.ndarray, scan_from_subject: np.ndarray) -> np.ndarray:
    """(k, 3) signed errors predicted - truth (k, 3), scan frame, turned into the subject's head frame
    (x the subject's left, y up, z forward) by the rotation of scan_from_subject (4, 4)."""
    A = np.asarray(scan_from_subject, np.float64)[:3, :3]
    R = A / np.cbrt(np.linalg.det(A))
    return (np.asarray(predicted) - np.asarray(truth)) @ R


def flipped_against(fit_vertices: np.ndarray, truth_vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) bool: triangles whose normal opposes the same triangle's normal on the truth mesh."""
    from facefit.mesh import face_normals

    return (face_normals(fit_vertices, faces, unit=False) * face_normals(truth_vertices, faces, unit=False)).sum(1) < 0


def snap_to_surface(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(k, 3) closest points of the triangle surface (vertices (n, 3), faces (m, 3)) to points (k, 3)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32))
    q = o3d.core.Tensor(np.ascontiguousarray(points, np.float32))
    return scene.compute_closest_points(q)["points"].numpy().astype(np.float64)


def noisy_given(truth: dict, names, noise_rms_mm: float, rng: np.random.Generator, scan) -> dict:
    """{name: (3,)} truth points with isotropic Gaussian noise of noise_rms_mm (3D RMS), snapped to
    the scan surface (what a person clicking on the scan gives)."""
    P = np.array([truth[n] for n in names]) + rng.normal(0.0, noise_rms_mm / np.sqrt(3.0), (len(names), 3))
    return dict(zip(names, snap_to_surface(P, scan.vertices, scan.faces)))


def frame_pitch_error(scan_from_head: np.ndarray, true_landmarks: dict, head) -> float:
    """Degrees the fit's head frame (the generic's Frankfurt frame under the fit's similarity (4, 4))
    is pitched down against the subject's own (from its true tragions and orbitales {name: (3,)}, scan
    frame): how far an apex taken along the fit's forward axis is tilted."""
    from facefit.generic import head_frame_from_landmarks

    S = np.asarray(scan_from_head, np.float64)
    fit_axes = head.head_frame()[:3, :3] @ (S[:3, :3] / np.cbrt(np.linalg.det(S[:3, :3]))).T  # rows x, y, z in the scan frame
    true_axes = head_frame_from_landmarks({k: true_landmarks[k] for k in ("t_l", "t_r", "or_l", "or_r")})[:3, :3]
    z = true_axes @ fit_axes[2]  # the fit's forward in the true head frame
    return float(np.degrees(np.arctan2(-z[1], z[2])))


def midline_apex(scan, scan_from_head: np.ndarray, near: np.ndarray, pitch_deg: float, head,
                 window_mm: float = 15.0, halfwidth_mm: float = 1.0) -> np.ndarray:
    """(3,) scan frame: the apex of the scan's surface (a Mesh, split to 0.5 mm) along the fit's
    Frankfurt forward tilted down by pitch_deg, among its points within halfwidth_mm of the sagittal
    plane through near (3,) and within window_mm of it (scan_from_head (4, 4): the fit's similarity).
    The project's gn (the chin's most anterior-inferior point) is the apex at 45 degrees."""
    from facefit.mesh import apply_transform
    from facefit.register.shape_evidence import densified, tip_direction

    to_fh = head.head_frame() @ np.linalg.inv(scan_from_head)
    V = apply_transform(to_fh, scan.vertices)
    c = apply_transform(to_fh, np.asarray(near, np.float64)[None])[0]
    keep = np.linalg.norm(V - c, axis=1) < 2.0 * window_mm
    tv, _ = densified(V[keep], (np.cumsum(keep) - 1)[scan.faces[keep[scan.faces].all(1)]], 0.5, 4)
    W = tv[(np.abs(tv[:, 0] - c[0]) < halfwidth_mm) & (np.linalg.norm(tv - c, axis=1) < window_mm)]
    return apply_transform(np.linalg.inv(to_fh), W[np.argmax(W @ tip_direction(pitch_deg))][None])[0]


def fitted_frame_pitch_error(fit_vertices: np.ndarray, true_landmarks: dict, head) -> float:
    """Degrees the fitted head's own Frankfurt frame (its tragions and orbitales, fit_vertices (n, 3)
    scan frame; the frame the nose tip's detector takes) is pitched down against the subject's."""
    from facefit.generic import head_frame_from_landmarks

    lm = head.points("landmarks")
    fit_z = head_frame_from_landmarks({k: fit_vertices[lm[k]] for k in ("t_l", "t_r", "or_l", "or_r")})[2, :3]
    z = head_frame_from_landmarks({k: true_landmarks[k] for k in ("t_l", "t_r", "or_l", "or_r")})[:3, :3] @ fit_z
    return float(np.degrees(np.arctan2(-z[1], z[2])))


def visible_face_bound(res, head=None) -> tuple[float, int]:
    """(share of the visible face bound, visible face vertices) of a FitResult: report.json's
    visible_face_bound_fraction, computed by facefit.register.fit.visible_face_vertices (the inner face
    seen from the front of the fit, whose closest scan point is within the scan's extent and faces it)."""
    return float(res.report["visible_face_bound_fraction"]), int(res.report["visible_face_vertices"])


def triangle_regions(head) -> np.ndarray:
    """(m,) region name of each generic-head triangle: ears, eyes, nose, mouth, chin or other (the
    majority of its corners)."""
    lab = np.full(head.n_vertices, "other", dtype=object)
    for r in ("eyes", "nose", "mouth", "chin"):
        lab[head.region(r)] = r
    lab[np.concatenate([head.ear_vertices("l"), head.ear_vertices("r")])] = "ears"
    corner = lab[head.faces]
    out = corner[:, 0].copy()
    two = corner[:, 1] == corner[:, 2]
    out[two] = corner[two, 1]
    return out


# ------------------------------------------------------------------------------------------
def bench_scan(task: dict) -> dict:
    """Fit one scan automatically and with the 8 noisy given points, measured against its truth.

    task: db, scan_id, scan_path, config (a TOML overlay or None), modes, noise_mm, seed, index."""
    from bench_register import fold_over_faces

    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.io import read_landmarks, read_scan
    from facefit.register.fit import fit_scan
    from facefit.synth.make_db import anatomical_pronasale

    cfg = load_config(task["config"]) if task["config"] else load_config()
    head = load_generic_head()
    lm = head.points("landmarks")
    names = list(lm)
    idx = np.array([lm[n] for n in names])
    db = Path(task["db"])
    scan, _ = read_scan(task["scan_path"], units="mm")
    tdir = db / "truth" / task["scan_id"]
    truth_head, _ = read_scan(tdir / "head.ply", units="mm")
    tl, _ = read_landmarks(tdir / "landmarks.json")
    tl = {k: np.asarray(v, np.float64) for k, v in tl.items()}
    pose = np.asarray(json.loads((tdir / "pose.json").read_text())["scan_from_subject"])
    truth_folded = fold_over_faces(truth_head.vertices, head.vertices, head.faces)
    regions = triangle_regions(head)
    # the nose tip's truth is Farkas' pronasale on the true surface, given and measured; the truth
    # vertex (2.6-3.4 mm lower on the subjects) is measured alongside
    prn_vertex = truth_head.vertices[lm["prn"]].copy()  # the truth landmarks hold the pronasale (make-db)
    tl["prn"] = anatomical_pronasale(truth_head.vertices, head.faces, lm["prn"], head)  # also for older databases
    rng = np.random.default_rng([int(task["seed"]), int(task["index"])])
    given = noisy_given(tl, GIVEN_NAMES, float(task["noise_mm"]), rng, scan)
    out = {"scan_id": task["scan_id"], "truth_fold_overs": int(truth_folded.sum()), "runs": {},
           "given_offset_mm": {n: float(np.linalg.norm(given[n] - tl[n])) for n in GIVEN_NAMES}}
    for mode in task["modes"]:
        t0 = time.perf_counter()
        try:
            res = fit_scan(scan, landmarks=given if mode == "given" else None, cfg=cfg)
        except Exception as exc:  # a failed fit is a result
            out["runs"][mode] = {"error": f"{type(exc).__name__}: {exc}"}
            print(f"bench_ood: {task['set']} {task['scan_id']} {mode}: {exc}", file=sys.stderr, flush=True)
            continue
        seconds = time.perf_counter() - t0
        V = np.asarray(res.vertices, np.float64)
        P, T = V[idx], np.array([tl[n] for n in names])
        err = np.linalg.norm(P - T, axis=1)
        signed = head_frame_errors(P, T, pose)
        flipped = flipped_against(V, truth_head.vertices, head.faces)
        folds = fold_over_faces(V, head.vertices, head.faces)
        out["runs"][mode] = {
            "seconds": seconds, "errors": dict(zip(names, err.tolist())),
            "signed": dict(zip(names, signed.tolist())), "fold_overs": int(folds.sum()),
            "flipped_vs_truth": int(flipped.sum()), "flipped_vs_truth_not_truth_folded": int((flipped & ~truth_folded).sum()),
            "flipped_regions": {r: int((flipped & (regions == r)).sum()) for r in np.unique(regions)},
            "n_faces": len(head.faces), "face_bound_fraction": float(res.report["face_bound_fraction"]),
            "visible_face_bound": visible_face_bound(res, head)[0],
            "confidence": res.report["confidence"]["value"], "level": res.report["confidence"]["level"],
            "sources": (res.report.get("feature_points") or {}).get("sources", {}),
            "prn_vertex": {"error": float(np.linalg.norm(P[names.index("prn")] - prn_vertex)),
                           "signed": head_frame_errors(P[names.index("prn")][None], prn_vertex[None], pose)[0].tolist()},
            "frame_pitch_deg": frame_pitch_error(res.scan_from_head, tl, head),
            "fitted_frame_pitch_deg": fitted_frame_pitch_error(V, tl, head),
        }
        print(f"bench_ood: {task['set']} {task['scan_id']} {mode}: crisp {np.mean([out['runs'][mode]['errors'][n] for n in CRISP]):.2f} mm, "
              f"{seconds:.1f} s", file=sys.stderr, flush=True)
    return out


# ------------------------------------------------------------------------------------------
# the real scan
def bench_james(folder: Path, modes, config: str | None = None) -> dict:
    """The real scan fitted (automatic, and with the 8 GIVEN_NAMES markup points): per matched markup
    point the distance to the fitted landmark, the bound fraction of the face, scan-to-fit distance
    over the scan within 90 mm of the fitted nose tip."""
    from bench_register import surface_distance

    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.io import read_scan
    from facefit.register.fit import fit_scan

    cfg = load_config(config) if config else load_config()
    scan, _ = read_scan(folder / "james.obj", units="mm")
    pts = np.asarray(json.loads((folder / "james.ljson").read_text())["groups"]["LJSON"]["landmarks"]["points"], np.float64)
    check(pts.shape == (68, 3), f"{folder / 'james.ljson'} has {pts.shape} points, expected 68 x 3")
    mark, how = markup_landmarks(pts)
    head = load_generic_head()
    out = {"matched": how, "runs": {}}
    for mode in modes:
        given = {n: mark[n] for n in GIVEN_NAMES} if mode == "given" else None
        t0 = time.perf_counter()
        res = fit_scan(scan, landmarks=given, cfg=cfg)
        seconds = time.perf_counter() - t0
        near = np.linalg.norm(scan.vertices - res.landmarks["prn"], axis=1) < 90.0
        s2f = surface_distance(scan.vertices[near], res.vertices, head.faces)
        out["runs"][mode] = {
            "seconds": seconds, "errors": {n: float(np.linalg.norm(res.landmarks[n] - p)) for n, p in mark.items()},
            "face_bound_fraction": float(res.report["face_bound_fraction"]),
            "visible_face_bound": visible_face_bound(res, head)[0],
            "scan_to_fit_median_mm": float(np.median(s2f)), "confidence": res.report["confidence"]["value"],
            "warnings": res.report["confidence"]["reasons"],
            # like with like: the fit's gn against the project's definition on the scan itself (the
            # markup's chin point is the jaw contour's lowest, about where the chin turns 60 degrees down)
            "gn_vs_scan_45_mm": float(np.linalg.norm(res.landmarks["gn"] - midline_apex(scan, res.scan_from_head, res.landmarks["gn"], 45.0, head))),
            "markup_gn_vs_scan_mm": {f"{a}": float(np.linalg.norm(mark["gn"] - midline_apex(scan, res.scan_from_head, mark["gn"], a, head)))
                                     for a in (45, 60, 90)},
        }
        print(f"bench_ood: james {mode}: crisp {np.mean([out['runs'][mode]['errors'][n] for n in CRISP]):.2f} mm, "
              f"bound {out['runs'][mode]['face_bound_fraction']:.2f}", file=sys.stderr, flush=True)
    return out


# ------------------------------------------------------------------------------------------
def aggregate(results: list[dict], names: list[str]) -> dict:
    """{mode: pooled measures} over one set's bench_scan outputs."""
    agg = {}
    for mode in MODES:
        runs = [r["runs"][mode] for r in results if mode in r["runs"] and "errors" in r["runs"][mode]]
        failed = sum(1 for r in results if mode in r["runs"] and "error" in r["runs"][mode])
        if not runs:
            continue
        E = np.array([[r["errors"][n] for n in names] for r in runs])
        B = np.array([[r["signed"][n] for n in names] for r in runs])
        regions = sorted(runs[0]["flipped_regions"])
        agg[mode] = {
            "n": len(runs), "failed": failed,
            "mean": dict(zip(names, E.mean(0).tolist())), "bias": dict(zip(names, B.mean(0).tolist())),
            "spread": dict(zip(names, np.linalg.norm(B - B.mean(0), axis=2).mean(0).tolist())),
            "crisp": float(E[:, [names.index(n) for n in CRISP]].mean()),
            "not_given": float(E[:, [names.index(n) for n in NOT_GIVEN]].mean()),
            "all": float(E.mean()),
            "max_bias": float(np.linalg.norm(B.mean(0), axis=1)[[names.index(n) for n in CRISP]].max()),
            "fold_overs": float(np.mean([r["fold_overs"] for r in runs])),
            "flipped_pct": float(np.mean([100.0 * r["flipped_vs_truth"] / r["n_faces"] for r in runs])),
            "flipped_new_pct": float(np.mean([100.0 * r["flipped_vs_truth_not_truth_folded"] / r["n_faces"] for r in runs])),
            "flipped_regions": {g: float(np.mean([r["flipped_regions"][g] for r in runs])) for g in regions},
            "face_bound": float(np.mean([r["face_bound_fraction"] for r in runs])),
            "visible_bound": float(np.mean([r["visible_face_bound"] for r in runs])),
            "seconds": float(np.median([r["seconds"] for r in runs])),
            "confidence": [float(np.min([r["confidence"] for r in runs])), float(np.max([r["confidence"] for r in runs]))],
            "levels": {lv: [float(np.mean([r["errors"][n] for n in CRISP])) for r in runs if r.get("level") == lv]
                       for lv in ("high", "medium", "low")},
            "colour_points": float(np.mean([sum(v == "colour" for v in r.get("sources", {}).values()) for r in runs])),
            "prn_vertex": {"mean": float(np.mean([r["prn_vertex"]["error"] for r in runs])),
                           "bias": np.mean([r["prn_vertex"]["signed"] for r in runs], 0).tolist(),
                           "crisp": float(np.mean([[r["prn_vertex"]["error"] if n == "prn" else r["errors"][n] for n in CRISP]
                                                   for r in runs]))},
            "frame_pitch_deg": [float(np.mean([r["frame_pitch_deg"] for r in runs])), float(np.std([r["frame_pitch_deg"] for r in runs]))],
            "fitted_frame_pitch_deg": [float(np.mean([r["fitted_frame_pitch_deg"] for r in runs])),
                                       float(np.std([r["fitted_frame_pitch_deg"] for r in runs]))],
        }
    return agg


def _b(v) -> str:
    return "(" + ", ".join(f"{x:+.1f}" for x in v) + ")"


def markdown(aggs: dict, james: dict | None, names: list[str], command: str, meta: dict) -> str:
    L = ["# Registration on unseen faces: in-distribution against out-of-distribution", "",
         f"Measured {meta['when']} with `{command}` ({meta['machine']}).", "",
         "* **ID**: population and shape prior from all of MakeHuman's targets (what earlier benchmarks measured).",
         "* **OOD**: population from half b of the targets (`makehuman.split_targets`, per folder by slider, seed "
         f"{meta['split_seed']}) plus free-form variation with peaks of 3-8 mm; the shape prior from half a only.",
         f"* {meta['n']} subjects each (`facefit make-db --n {meta['n']} --seed {meta['seed']}`, {meta['scanner']}, full "
         "resolution, random pose, bathing caps); the same draws (ages, poses, scanner noise) in both sets.",
         f"* *given*: 8 points ({', '.join(GIVEN_NAMES)}), the truth plus {meta['noise_mm']} mm RMS isotropic noise, "
         "snapped to the scan surface; *auto*: no points.",
         "* bias: the mean signed error (fit - truth) in the head frame, (x the subject's left, y up, z forward) mm; "
         "spread: the mean distance of the errors from that bias.", "",
         "## Summary", "",
         "| | ID auto | OOD auto | ID given | OOD given | target (OOD) |", "|---|---|---|---|---|---|"]

    def cell(s, m, key, fmt="{:.2f}"):
        a = aggs.get(s, {}).get(m)
        return "–" if a is None else fmt.format(a[key])
    rows = [("crisp 10 (en, ex, prn, sn, ch, ls, li), mean mm", "crisp", "{:.2f}", "auto 1.2, given 1.0"),
            ("largest bias of the crisp 10, mm", "max_bias", "{:.2f}", "auto 0.7"),
            ("ls, li, se, gn, mean mm", "not_given", "{:.2f}", "given 2.0"),
            ("all 38 landmarks, mean mm", "all", "{:.2f}", ""),
            ("fold-overs (against the generic head), a scan", "fold_overs", "{:.1f}", "0"),
            ("triangles flipped against the true surface, %", "flipped_pct", "{:.2f}", "0.3"),
            ("... of them not folded in the truth itself, %", "flipped_new_pct", "{:.2f}", ""),
            ("inner face bound, fraction", "face_bound", "{:.3f}", ""),
            ("visible inner face bound (seen from the front), fraction", "visible_bound", "{:.3f}", "0.9 (real scans)"),
            ("seconds a fit (median, fit_scan)", "seconds", "{:.2f}", "")]
    for label, key, fmt, target in rows:
        L.append(f"| {label} | {cell('id', 'auto', key, fmt)} | {cell('ood', 'auto', key, fmt)} | "
                 f"{cell('id', 'given', key, fmt)} | {cell('ood', 'given', key, fmt)} | {target} |")
    fails = {f"{s} {m}": a["failed"] for s in aggs for m, a in aggs[s].items()}
    colour = {f"{s} {m}": round(a["colour_points"], 1) for s in aggs for m, a in aggs[s].items()}
    L += ["", f"Failed (or refused) fits: {fails}. Feature points taken from the colour image, a fit: {colour}.", "",
          "### Confidence levels against the crisp-10 error", "",
          "| set, mode | high: fits, mean (max) mm | medium | low |", "|---|---|---|---|"]
    for s in aggs:
        for m, a in aggs[s].items():
            cells = [f"{len(v)}, {np.mean(v):.2f} ({np.max(v):.2f})" if v else "0" for v in a["levels"].values()]
            L.append(f"| {s} {m} | " + " | ".join(cells) + " |")
    L += ["", "### The nose tip against both definitions, and the fit's pitch", "",
          "prn's truth above (given and measured) is Farkas' pronasale, the apex along the forward axis of the subject's "
          "own Frankfurt frame on the true surface (`shape_evidence.farkas_pronasale`); the database's truth vertex (the "
          "generic's front-most vertex carried by the targets, 2.6-3.4 mm lower on the subjects) beside it. The fit's pitch: "
          "the forward axis of its similarity's frame and of the fitted head's own Frankfurt frame (its tragions and "
          "orbitales) against the subject's own, degrees down (mean, sd).", "",
          "| set, mode | prn vs Farkas' pronasale: mean, bias | prn vs the truth vertex: mean, bias | crisp 10 with the truth vertex | pitch error, similarity | pitch error, fitted Frankfurt |",
          "|---|---|---|---|---|---|"]
    for s in aggs:
        for m, a in aggs[s].items():
            pv = a["prn_vertex"]
            L.append(f"| {s} {m} | {a['mean']['prn']:.2f}, {_b(a['bias']['prn'])} | {pv['mean']:.2f}, {_b(pv['bias'])} | "
                     f"{pv['crisp']:.2f} | {a['frame_pitch_deg'][0]:+.1f}, {a['frame_pitch_deg'][1]:.1f} | "
                     f"{a['fitted_frame_pitch_deg'][0]:+.1f}, {a['fitted_frame_pitch_deg'][1]:.1f} |")
    L.append("")
    for m in MODES:
        if not all(m in aggs.get(s, {}) for s in SETS):
            continue
        L += [f"## Per landmark, {m}", "",
              "| landmark | ID mean | ID bias (x, y, z) | OOD mean | OOD bias (x, y, z) | OOD spread |",
              "|---|---|---|---|---|---|"]
        for n in names:
            a, b = aggs["id"][m], aggs["ood"][m]
            mark = "**" if n in CRISP else ""
            L.append(f"| {mark}{n}{mark} | {a['mean'][n]:.2f} | {_b(a['bias'][n])} | {b['mean'][n]:.2f} | "
                     f"{_b(b['bias'][n])} | {b['spread'][n]:.2f} |")
        L.append("")
        L += [f"Flipped triangles against the truth by region ({m}, a scan): "
              + "; ".join(f"{s}: " + ", ".join(f"{g} {v:.1f}" for g, v in aggs[s][m]["flipped_regions"].items())
                          for s in SETS), ""]
    if james:
        L += ["## The real scan (james)", "",
              "Markup points matched to Farkas landmarks (menpo's order of the iBUG 68 points):", ""]
        L += [f"* `{n}`: {d}" for n, d in james["matched"].items()]
        L += ["", "| landmark | " + " | ".join(james["runs"]) + " |", "|---|" + "---|" * len(james["runs"])]
        for n in james["matched"]:
            L.append(f"| {n} | " + " | ".join(f"{r['errors'][n]:.2f}" for r in james["runs"].values()) + " |")
        for label, key in (("crisp 10 mean, mm", None), ("inner face bound", "face_bound_fraction"),
                           ("visible inner face bound", "visible_face_bound"),
                           ("scan-to-fit median (scan within 90 mm of the nose tip), mm", "scan_to_fit_median_mm"),
                           ("gn against the scan's own 45-degree chin apex (the project's gn), mm", "gn_vs_scan_45_mm"),
                           ("confidence", "confidence"), ("seconds", "seconds")):
            vals = [np.mean([r["errors"][n] for n in CRISP]) if key is None else r[key] for r in james["runs"].values()]
            L.append(f"| {label} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
        r0 = next(iter(james["runs"].values()))
        L += ["", "The markup's chin point (menpo 8) from the scan's midline apex along forward tilted down by 45 "
              "(the project's gn), 60 and 90 degrees, mm: " + ", ".join(f"{a}: {v:.2f}" for a, v in r0["markup_gn_vs_scan_mm"].items())]
        L.append("")
    return "\n".join(L) + "\n"


def make_databases(work: Path, n: int, seed: int, scanner: str, split_seed: int) -> dict:
    """{set: (database folder, config overlay path or None)}, made with `facefit make-db` when missing."""
    import os
    import subprocess

    work.mkdir(parents=True, exist_ok=True)
    overlay = work / "ood.toml"
    overlay.write_text(OOD_CONFIG.format(seed=split_seed))
    out = {"id": (work / "db_id", None), "ood": (work / "db_ood", str(overlay))}
    for s, (db, config) in out.items():
        if (db / "catalog.sqlite").is_file():
            continue
        env = dict(os.environ)
        env.pop("FACEFIT_CONFIG", None)
        if config:
            env["FACEFIT_CONFIG"] = config
        cmd = [sys.executable, "-m", "facefit.cli", "make-db", "--out", str(db), "--n", str(n), "--seed", str(seed),
               "--workers", "1", "--scanner", scanner]
        check(subprocess.run(cmd, env=env).returncode == 0, f"{' '.join(cmd)} failed: run it by hand to see why")
    return out


def merged_toml(base: Path, over: Path) -> str:
    """The TOML text of over's tables merged over base's (a key of both: over's), so that the overlay
    may set keys of the sections the OOD overlay sets ([register.prior] ...)."""
    import tomllib

    from facefit.config import _merge

    def flat(d: dict, prefix: str = ""):
        leaves = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if leaves:
            yield prefix, leaves
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, f"{prefix}.{k}" if prefix else k)

    merged = _merge(tomllib.loads(base.read_text()), tomllib.loads(over.read_text()))
    lines = []
    for table, leaves in flat(merged):
        lines += ([f"[{table}]"] if table else []) + [f"{k} = {json.dumps(v)}" for k, v in leaves.items()] + [""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, required=True, help="folder for the two databases (made once, reused)")
    p.add_argument("--n", type=int, default=24)
    p.add_argument("--seed", type=int, default=31, help="population seed (both sets)")
    p.add_argument("--split-seed", type=int, default=0, help="makehuman.split_targets seed")
    p.add_argument("--scanner", choices=["cylindrical", "structured-light"], default="cylindrical")
    p.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    p.add_argument("--sets", nargs="+", choices=SETS, default=list(SETS))
    p.add_argument("--given-noise-mm", type=float, default=1.0, help="RMS (3D) of the noise on the given points")
    p.add_argument("--limit", type=int, help="the first N scans of each set")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--james", type=Path, help="the real scan's folder (james.obj, james.ljson)")
    p.add_argument("--extra-config", type=Path, help="a TOML overlay for the fits of both sets (sections other "
                                                      "than the OOD overlay's), e.g. to try a setting")
    p.add_argument("--out", type=Path, help="markdown report")
    p.add_argument("--json", type=Path, help="every per-scan measure")
    args = p.parse_args(argv)
    command = "python tools/bench_ood.py " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))

    import os

    from facefit.generic import load_generic_head
    from facefit.pipeline.cache import atomic_write_json, atomic_write_text
    from facefit.pipeline.catalog import Catalog
    from facefit.pipeline.executors import run_batch

    sys.path.insert(0, str(REPO / "tools"))
    dbs = make_databases(args.work, args.n, args.seed, args.scanner, args.split_seed)
    if args.extra_config:
        # both sets' fits see the overlay: the ID set alone, the OOD set after its own
        both = args.work / f"ood_extra_{args.extra_config.stem}.toml"
        both.write_text(merged_toml(Path(dbs["ood"][1]), args.extra_config))
        dbs = {"id": (dbs["id"][0], str(args.extra_config)), "ood": (dbs["ood"][0], str(both))}
    names = list(load_generic_head().points("landmarks"))
    load0 = os.getloadavg()[0]
    results, aggs = {}, {}
    for s in args.sets:
        db, config = dbs[s]
        scans = Catalog(db).scans()[: args.limit or None]
        tasks = [{"set": s, "db": str(db), "scan_id": sc["scan_id"], "scan_path": str(db / sc["path"]), "config": config,
                  "modes": args.modes, "noise_mm": args.given_noise_mm, "seed": args.seed, "index": i}
                 for i, sc in enumerate(scans)]
        batch = run_batch(bench_scan, tasks, workers=args.workers, desc=f"bench_ood {s}")
        results[s] = [r for _, r, err in batch if r is not None]
        for t, r, err in batch:
            if r is None:
                print(f"bench_ood: {s} {t['scan_id']} could not be benchmarked: {err}", file=sys.stderr)
        aggs[s] = aggregate(results[s], names)
    james = bench_james(args.james, args.modes, dbs["id"][1]) if args.james else None
    meta = {"when": time.strftime("%Y-%m-%d %H:%M"), "n": args.n if not args.limit else min(args.n, args.limit),
            "seed": args.seed, "split_seed": args.split_seed, "scanner": args.scanner, "noise_mm": args.given_noise_mm,
            "machine": f"{os.cpu_count()} cores, workers={args.workers}, load average {load0:.1f} -> {os.getloadavg()[0]:.1f}"}
    text = markdown(aggs, james, names, command, meta)
    print(text)
    if args.out:
        atomic_write_text(args.out, text)
    if args.json:
        atomic_write_json(args.json, {"command": command, "meta": meta, "aggregate": aggs, "scans": results, "james": james})
    return 0


if __name__ == "__main__":
    sys.exit(main())
