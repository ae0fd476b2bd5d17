#!/usr/bin/env python
"""Does the fit's confidence tell good fits from bad ones? A battery of inputs that hold no face (or
not enough of one) beside good scans, every one fitted automatically.

Good: the first --n scans of the two databases of tools/bench_ood.py (in- and out-of-distribution,
their landmark error against the truth known) and the real scan (--james). Bad, cut from the first
--bad scans of the in-distribution database with the truth pose: the back half of the head (behind
the plane through the ear canals), the crown above the eyebrows, a flat plane, a sphere the size of
a head. Printed per input: refused or not (and why), the confidence, its level and its reasons, and
for the simulated good fits the crisp-10 landmark error.

    python tools/bench_confidence.py --work /tmp/ood --n 12 --bad 3 --james ../shared/real-scans/james \\
        --json /tmp/ood/confidence.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / "tools"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

CRISP = ("en_l", "en_r", "ex_l", "ex_r", "prn", "sn", "ch_l", "ch_r", "ls", "li")


def cut_scan(scan, keep_face: np.ndarray):
    """The scan (a Mesh) with only the faces keep_face (m,) bool, unused vertices dropped."""
    from facefit.mesh import Mesh

    F = scan.faces[keep_face]
    used = np.unique(F)
    remap = np.full(scan.n_vertices, -1, np.int64)
    remap[used] = np.arange(len(used))
    uv = None if scan.uv is None else scan.uv[used]
    return Mesh(scan.vertices[used], remap[F], uv=uv, texture=scan.texture)


def plane(size_mm: float = 220.0, n: int = 120):
    """A flat square grid mesh in the x-y plane (the issue's plane test)."""
    from facefit.mesh import Mesh

    g = np.linspace(-size_mm / 2, size_mm / 2, n)
    X, Y = np.meshgrid(g, g)
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    i = (np.arange(n - 1)[None, :] + n * np.arange(n - 1)[:, None]).ravel()
    F = np.concatenate([np.stack([i, i + 1, i + n + 1], 1), np.stack([i, i + n + 1, i + n], 1)])
    return Mesh(V, F)


def sphere(radius_mm: float = 90.0):
    import open3d as o3d

    from facefit.mesh import Mesh

    s = o3d.geometry.TriangleMesh.create_sphere(radius=radius_mm, resolution=120)
    return Mesh(np.asarray(s.vertices), np.asarray(s.triangles))


def bad_inputs(db: Path, scan_id: str) -> dict:
    """{name: Mesh} cut from one simulated scan with its truth pose (head frame: x left, y up, z forward)."""
    from facefit.io import read_landmarks, read_scan
    from facefit.mesh import apply_transform

    scan, _ = read_scan(db / "scans" / scan_id / "scan.obj", units="mm")
    pose = np.asarray(json.loads((db / "truth" / scan_id / "pose.json").read_text())["scan_from_subject"])
    lm, _ = read_landmarks(db / "truth" / scan_id / "landmarks.json")
    H = apply_transform(np.linalg.inv(pose), scan.vertices)
    tl = {k: apply_transform(np.linalg.inv(pose), np.asarray(v)[None])[0] for k, v in lm.items()}
    centre = H[scan.faces].mean(1)
    ear_z = (tl["t_l"][2] + tl["t_r"][2]) / 2
    brow_y = max(tl["en_l"][1], tl["en_r"][1]) + 12.0
    return {"back half": cut_scan(scan, centre[:, 2] < ear_z), "above the brows": cut_scan(scan, centre[:, 1] > brow_y)}


def fit_one(scan, cfg) -> dict:
    """Fit automatically; {refused, error | confidence, level, reasons, report, landmarks}."""
    from facefit.errors import FacefitError
    from facefit.register.fit import fit_scan

    try:
        res = fit_scan(scan, cfg=cfg)
    except FacefitError as exc:
        return {"refused": True, "error": str(exc)}
    from facefit.generic import load_generic_head

    head = load_generic_head()
    c = res.report["confidence"]
    regions = {r: float(res.bound[head.region(r)].mean()) for r in ("eyes", "nose", "mouth", "chin")}
    ev = (res.report.get("evidence") or {}).get("detections") or {}
    return {"refused": False, "regions": regions, "rigid_score": res.report["rigid"].get("score"),
            "runner_up": res.report["rigid"].get("runner_up_score"),
            "residual_face_mm": res.report["residual_mm"]["median_face"],
            "prior_mean_mm": (res.report.get("shape_prior") or {}).get("rounds", [{}])[-1].get("mean_mm"),
            "evidence_accepted": sum(1 for d in ev.values() if d["accepted"]),
            "evidence_confidence": float(np.mean([d["confidence"] for d in ev.values()])) if ev else 0.0,
            "profile": [c.get("profile_offset_mm") for c in res.report.get("feature_checks", [])][:1],
            "pose_retry": res.report.get("pose_retry"), "confidence": c["value"], "level": c["level"], "reasons": c["reasons"],
            "face_bound": res.report["face_bound_fraction"], "landmarks": {n: p.tolist() for n, p in res.landmarks.items()},
            "report": {k: res.report.get(k) for k in ("rigid", "residual_mm", "quality") if k in res.report}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, required=True, help="tools/bench_ood.py's --work (db_id, db_ood, ood.toml)")
    p.add_argument("--n", type=int, default=12, help="good scans of each database")
    p.add_argument("--bad", type=int, default=3, help="scans to cut the bad inputs from")
    p.add_argument("--james", type=Path)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)

    from facefit.config import load_config
    from facefit.io import read_landmarks, read_scan
    from facefit.pipeline.catalog import Catalog

    rows = []
    cfg_id, cfg_ood = load_config(), load_config(args.work / "ood.toml")
    for s, cfg in (("id", cfg_id), ("ood", cfg_ood)):
        db = args.work / f"db_{s}"
        for sc in Catalog(db).scans()[: args.n]:
            scan, _ = read_scan(db / sc["path"], units="mm")
            r = fit_one(scan, cfg)
            if not r["refused"]:
                tl, _ = read_landmarks(db / "truth" / sc["scan_id"] / "landmarks.json")
                r["crisp_mm"] = float(np.mean([np.linalg.norm(np.asarray(r["landmarks"][n]) - tl[n]) for n in CRISP]))
            rows.append({"input": f"{s} {sc['scan_id']}", "good": True, **r})
            print(_line(rows[-1]), flush=True)
    if args.james:
        scan, _ = read_scan(args.james / "james.obj", units="mm")
        rows.append({"input": "james", "good": True, **fit_one(scan, cfg_id)})
        print(_line(rows[-1]), flush=True)
    db = args.work / "db_id"
    for sc in Catalog(db).scans()[: args.bad]:
        for name, mesh in bad_inputs(db, sc["scan_id"]).items():
            rows.append({"input": f"{name} ({sc['scan_id']})", "good": False, **fit_one(mesh, cfg_id)})
            print(_line(rows[-1]), flush=True)
    for name, mesh in (("plane", plane()), ("sphere", sphere())):
        rows.append({"input": name, "good": False, **fit_one(mesh, cfg_id)})
        print(_line(rows[-1]), flush=True)
    good = [r["confidence"] for r in rows if r["good"] and not r["refused"]]
    bad = [r["confidence"] for r in rows if not r["good"] and not r["refused"]]
    refused_good = [r["input"] for r in rows if r["good"] and r["refused"]]
    print(f"good fits: {len(good)}, confidence {min(good, default=float('nan')):.3f}-{max(good, default=float('nan')):.3f}; "
          f"good inputs refused: {refused_good}")
    print(f"bad inputs: {sum(1 for r in rows if not r['good'])}, refused {sum(1 for r in rows if not r['good'] and r['refused'])}, "
          f"fitted with confidence {sorted(bad)}")
    ok = not refused_good and (not bad or max(bad) < min(good))
    print("every bad input below every good fit (or refused):", ok)
    if args.json:
        from facefit.pipeline.cache import atomic_write_json

        atomic_write_json(args.json, {"rows": [{k: v for k, v in r.items() if k != "landmarks"} for r in rows]})
    return 0


def _line(r: dict) -> str:
    if r["refused"]:
        return f"{r['input']:28s} refused: {r['error'][:110]}"
    err = f" crisp {r['crisp_mm']:.2f} mm" if "crisp_mm" in r else ""
    reg = " ".join(f"{k[0]}{v:.2f}" for k, v in r["regions"].items())
    return (f"{r['input']:24s} conf {r['confidence']:.3f} {r['level']:6s}{err} bound {r['face_bound']:.2f} [{reg}] "
            f"rigid {r['rigid_score']:.2f}/{r['runner_up'] or 0:.2f} resid {r['residual_face_mm']:.2f} prior {r['prior_mean_mm'] or 0:.2f} "
            f"ev {r['evidence_accepted']} {r['evidence_confidence']:.2f} prof {r['profile']} retry {bool(r['pose_retry'])}")


if __name__ == "__main__":
    sys.exit(main())
