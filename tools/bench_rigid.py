#!/usr/bin/env python
"""Benchmark the automatic rigid normalisation (facefit.register.rigid.rigid_align) against ground truth.

    python tools/bench_rigid.py [--db DB] [--n 60] [--seed 101] [--variants full,frontal,half,mask] [--limit K] [--fit]

Without --db a database of --n low-resolution make-db scans (seed --seed, not the tests' seed) is made
in a temporary folder. For each scan (cleaned as `facefit fit` does) and each variant:
  full     the make-db scan as it is (random uniform rotation, cap, neck and shoulders, holes);
  frontal  only the part a structured-light camera in front of the face sees (within 25 degrees of
           the face's forward direction);
  half     one side: the part a camera 55-75 degrees to the subject's left or right sees;
  mask     a face mask: the triangles within 80-100 mm (--mask-mm) of the subject's nose tip (no
           ears, crown or neck), as photogrammetry or a cropped export gives;
the similarity is compared with the truth similarity: Procrustes (with scale) of the generic head's
inner-face vertices onto the subject's (DB/truth/<id>/head.ply, in the scan's frame). Each variant's
cut draws from its own generator (seed, scan), so it does not depend on which variants are listed.
Reported per scan: rotation error (degrees), translation error (mm, where the two similarities put
the generic head's inner face), scale error (%), wall and CPU seconds; then a summary per variant
with the failures (rotation error > --fail-deg) and how often the cascade's wide stage, the fallback
and the one-sided fit ran. With --fit each cut is also fitted automatically (`fit_scan`, which retries
the rigid stage's runner-up poses when a fit binds too little of the face): mean landmark error
against DB/truth/<id>/landmarks.json, over all landmarks and over those the cut shows (the truth
landmark within --shown-mm of a cut vertex; the others the prior predicts), the fit's confidence, and
whether the retry ran. Configuration overrides: $FACEFIT_CONFIG (a TOML merged over the defaults).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(REPO))
from facefit.mesh import procrustes  # noqa: E402
from facefit.synth.scanner import visible_part  # noqa: E402


def inner_face_indices(head) -> np.ndarray:
    """Generic-head vertex indices (k,) of the inner face (register.rigid.inner_face_vertices)."""
    from facefit.register.rigid import inner_face_vertices

    return np.nonzero(inner_face_vertices(head))[0]


def rotate_about(axis: np.ndarray, deg: float) -> np.ndarray:
    from facefit.mesh import rotation_from_vector

    a = np.asarray(axis, float)
    return rotation_from_vector(a / np.linalg.norm(a) * np.radians(deg))


def variant_scan(scan, truth_T: np.ndarray, variant: str, rng: np.random.Generator, nose_tip: np.ndarray | None = None,
                 mask_mm: tuple = (80.0, 100.0)):
    """The scan (Mesh) cut as `variant` ('full', 'frontal', 'half', 'mask'); truth_T the 4x4 truth
    similarity head -> scan (its rotation gives the face's forward and up directions in the scan
    frame); nose_tip (3,) the subject's, scan frame, and mask_mm the range of the mask's radius (for
    'mask')."""
    from facefit.mesh import submesh

    if variant == "full":
        return scan
    if variant == "mask":
        near = np.linalg.norm(scan.vertices - nose_tip, axis=1) <= rng.uniform(*mask_mm)
        return submesh(scan, near[scan.faces].all(1))[0]
    R = truth_T[:3, :3] / np.cbrt(np.linalg.det(truth_T[:3, :3]))
    fwd, up = R @ [0.0, 0.0, 1.0], R @ [0.0, 1.0, 0.0]
    if variant == "frontal":
        tilt = rng.normal(size=3)
        tilt -= (tilt @ fwd) * fwd
        d = rotate_about(tilt, rng.uniform(0, 25)) @ fwd
        return visible_part(scan, d, 0.1)
    if variant == "half":
        side = rng.choice([-1.0, 1.0])
        d = rotate_about(up, side * rng.uniform(55, 75)) @ fwd
        return visible_part(scan, d, 0.1)
    raise ValueError(f"unknown variant {variant}")


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    """Angle (degrees) between the rotations of two 4x4 similarities."""
    Ra = A[:3, :3] / np.cbrt(np.linalg.det(A[:3, :3]))
    Rb = B[:3, :3] / np.cbrt(np.linalg.det(B[:3, :3]))
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def _cpu() -> float:
    t = os.times()
    return t.user + t.system


def bench_one(db: Path, sid: str, variants: list[str], head, cfg: dict, seed: int, fit: bool = False,
              shown_mm: float = 3.0, mask_mm: tuple = (80.0, 100.0)) -> list[dict]:
    """Each variant's cut of one scan through fit_scan's own first steps (register.fit.prepare_scan:
    cleanup, head-size check, surface; register.fit.search_pose: the search on the large pieces, with
    the averaged normals where the scan's own do not align), timed and compared with the truth."""
    from facefit.cleanup import clean
    from facefit.errors import FacefitError
    from facefit.io import read_mesh, read_scan
    from facefit.mesh import apply_transform
    from facefit.register.config import fit_config
    from facefit.register.fit import prepare_scan, search_pose
    from facefit.register.rigid import decompose_similarity

    fc = fit_config(cfg)
    scan, _ = read_scan(db / "scans" / sid / "scan.obj", units="mm")
    scan = clean(scan, fc.cleanup).mesh  # the cuts are of the cleaned scan (fit_scan cleans each cut again)
    tv = read_mesh(db / "truth" / sid / "head.ply").vertices
    idx = inner_face_indices(head)
    T_true = procrustes(head.vertices[idx], tv[idx], scale=True)
    s_true = decompose_similarity(T_true)[0]
    rows = []
    for var in variants:
        # a fresh generator per variant: a variant's cut does not depend on which others are listed
        whole = variant_scan(scan, T_true, var, np.random.default_rng([seed, int(sid.lstrip("s") or 0)]),
                             tv[head.points("landmarks")["prn"]], mask_mm)
        row = {"scan": sid, "variant": var, "points": int(whole.n_vertices)}
        if fit:
            row.update(fit_row(whole, db, sid, cfg, shown_mm))
        w0, c0 = time.perf_counter(), _cpu()
        try:
            cleaned, surface = prepare_scan(whole, fc)
            w0, c0 = time.perf_counter(), _cpu()  # the search's time alone (report "seconds" rigid)
            pose = search_pose(cleaned.mesh, surface, head, cleaned.large_faces, fc.rigid, fc.surface)
        except FacefitError as e:
            row.update(error=str(e), wall_s=time.perf_counter() - w0, cpu_s=_cpu() - c0)
            rows.append(row)
            continue
        row["wall_s"], row["cpu_s"] = time.perf_counter() - w0, _cpu() - c0
        S, rep = pose.similarity, pose.search
        p = head.vertices[idx]
        row["rot_deg"] = rotation_error_deg(S, T_true)
        row["trans_mm"] = float(np.linalg.norm(apply_transform(S, p) - apply_transform(T_true, p), axis=1).mean())
        row["scale_pct"] = 100.0 * (pose.scale / s_true - 1.0)
        row["score"] = pose.score
        row["runner_up"] = pose.runner_up_score
        row.update({k: bool(rep[k]) for k in ("fallback", "wide", "one_sided") if k in rep})
        row["averaged_normals"] = "normals" in rep
        rows.append(row)
    return rows


def fit_row(scan, db: Path, sid: str, cfg: dict, shown_mm: float = 3.0) -> dict:
    """The automatic fit of scan (a cut, cleaned): fit_lm_mm (mean landmark error), fit_shown_mm (over
    the landmarks within shown_mm of a scan vertex), fit_confidence (its level), fit_retried (the
    runner-up poses were tried), fit_s; or fit_error."""
    from bench_register import landmark_errors
    from scipy.spatial import cKDTree
    from facefit.errors import FacefitError
    from facefit.register.fit import fit_scan

    truth = json.loads((db / "truth" / sid / "landmarks.json").read_text())["landmarks"]
    t0 = time.perf_counter()
    try:
        r = fit_scan(scan, None, cfg=cfg)
    except FacefitError as e:
        return {"fit_error": str(e)}
    names = list(r.landmarks)
    err = np.array(list(landmark_errors(r.landmarks, truth, names).values()))
    shown = cKDTree(scan.vertices).query(np.array([truth[n] for n in names], float))[0] <= shown_mm
    return {"fit_lm_mm": float(err.mean()), "fit_shown_mm": float(err[shown].mean()) if shown.any() else float("nan"),
            "fit_worst_shown": names[int(np.argmax(np.where(shown, err, -1)))] if shown.any() else "",
            "fit_confidence": r.report["confidence"]["level"],
            "fit_retried": "pose_retry" in r.report, "fit_s": time.perf_counter() - t0}


def summarise_fits(rows: list[dict], fail_mm: float = 5.0) -> str:
    """Per variant: the automatic fits' landmark error, failures (over fail_mm, or an error) and their
    confidence levels, retries."""
    lines = []
    for var in dict.fromkeys(r["variant"] for r in rows):
        rs = [r for r in rows if r["variant"] == var and ("fit_lm_mm" in r or "fit_error" in r)]
        if not rs:
            continue
        ok = [r for r in rs if "fit_lm_mm" in r]
        lm = np.array([r["fit_lm_mm"] for r in ok])
        shown = np.array([r["fit_shown_mm"] for r in ok])
        worst = max(ok, key=lambda r: r["fit_shown_mm"]) if ok else None
        bad = [r for r in ok if r["fit_lm_mm"] > fail_mm]
        levels = ", ".join(sorted({r["fit_confidence"] for r in bad})) or "-"
        lines.append(
            f"{var:8s} fits n={len(rs):3d}  landmarks mean {lm.mean():.2f} median {np.median(lm):.2f} mm  "
            f"shown mean {np.nanmean(shown):.2f} worst {worst['fit_shown_mm']:.2f} ({worst['scan']}, {worst['fit_worst_shown']}) mm  "
            f"over {fail_mm:g} mm {len(bad)} (confidence {levels})  errors {len(rs) - len(ok)}  "
            f"retried {sum(r['fit_retried'] for r in ok)}  fit s median {np.median([r['fit_s'] for r in ok]):.2f}")
    return "\n".join(lines)


def summarise(rows: list[dict], fail_deg: float) -> str:
    lines = []
    for var in dict.fromkeys(r["variant"] for r in rows):
        rs = [r for r in rows if r["variant"] == var]
        ok = [r for r in rs if "rot_deg" in r]
        rot = np.array([r["rot_deg"] for r in ok])
        tr = np.array([r["trans_mm"] for r in ok])
        sc = np.abs([r["scale_pct"] for r in ok])
        wall = np.array([r["wall_s"] for r in rs])
        cpu = np.array([r["cpu_s"] for r in rs])
        fails = int((rot > fail_deg).sum()) + (len(rs) - len(ok))
        stages = "  ".join(f"{k} {sum(r.get(k, False) for r in rs)}" for k in ("wide", "fallback", "one_sided",
                                                                              "averaged_normals")
                           if any(k in r for r in rs))
        lines.append(
            f"{var:8s} n={len(rs):3d}  failures(>{fail_deg:g} deg or error)={fails}  "
            f"rot median {np.median(rot):.2f} p95 {np.percentile(rot, 95):.2f} max {rot.max():.2f} deg  "
            f"trans median {np.median(tr):.2f} max {tr.max():.2f} mm  |scale| median {np.median(sc):.2f} max {sc.max():.2f} %  "
            f"wall median {np.median(wall):.3f} max {wall.max():.3f} s  cpu median {np.median(cpu):.3f} max {cpu.max():.3f} s"
            + (f"  ({stages})" if stages else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    from facefit.config import load_config
    from facefit.generic import load_generic_head

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--db", default=None, help="a make-db database (default: make one in a temporary folder)")
    p.add_argument("--n", type=int, default=60, help="scans of the database made without --db")
    p.add_argument("--seed", type=int, default=101, help="seed of that database and of the variant cuts")
    p.add_argument("--resolution", default="low", choices=["low", "full"])
    p.add_argument("--variants", default="full", help="comma list of full, frontal, half, mask")
    p.add_argument("--mask-mm", default="80,100", help="the mask's radius range LO,HI (mm), drawn per scan")
    p.add_argument("--shown-mm", type=float, default=3.0, help="with --fit: a truth landmark this near the cut is one it shows")
    p.add_argument("--limit", type=int, default=0, help="only the first K scans (0: all)")
    p.add_argument("--fail-deg", type=float, default=10.0)
    p.add_argument("--json", default=None, help="write the rows here")
    p.add_argument("--fit", action="store_true", help="also fit each cut automatically (slower: about 1.5 s a cut)")
    args = p.parse_args(argv)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    tmp = None
    if args.db is None:
        from facefit.synth.make_db import make_db

        tmp = tempfile.mkdtemp(prefix="facefit_bench_rigid_")
        db = Path(tmp) / "db"
        print(f"making {args.n} {args.resolution}-resolution scans (seed {args.seed}) in {db}", file=sys.stderr)
        make_db(db, args.n, args.seed, 1, args.resolution)
    else:
        db = Path(args.db)
    try:
        cfg = load_config()
        head = load_generic_head()
        import open3d  # noqa: F401  (the one-off import is not the alignment's time)

        ids = sorted(d.name for d in (db / "scans").iterdir() if (d / "scan.obj").is_file())
        if args.limit:
            ids = ids[: args.limit]
        from tqdm import tqdm

        rows = []
        print(f"{'scan':8s} {'variant':8s} {'points':>7s} {'rot_deg':>8s} {'trans_mm':>9s} {'scale_%':>8s} "
              f"{'score':>6s} {'runner':>6s} {'wall_s':>7s} {'cpu_s':>6s}")
        for sid in tqdm(ids, desc="bench-rigid", file=sys.stderr):
            for r in bench_one(db, sid, variants, head, cfg, args.seed, args.fit, args.shown_mm,
                               tuple(float(x) for x in args.mask_mm.split(","))):
                rows.append(r)
                if "rot_deg" in r:
                    tqdm.write(f"{r['scan']:8s} {r['variant']:8s} {r['points']:7d} {r['rot_deg']:8.2f} {r['trans_mm']:9.2f} "
                               f"{r['scale_pct']:8.2f} {r['score']:6.3f} {r['runner_up']:6.3f} {r['wall_s']:7.3f} "
                               f"{r['cpu_s']:6.2f}", file=sys.stdout)
                else:
                    tqdm.write(f"{r['scan']:8s} {r['variant']:8s} {r['points']:7d} ERROR {r['error']}", file=sys.stdout)
        print(summarise(rows, args.fail_deg))
        if args.fit:
            print(summarise_fits(rows))
        if args.json:
            from facefit.pipeline.cache import atomic_write_json

            atomic_write_json(args.json, rows)
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
