#!/usr/bin/env python
"""Fit a fixed set of simulated scans and compare the fits before and after a code change.

A refactor that must not change behaviour is checked with it: the same scans (cylindrical and
structured light, made by `facefit make-db` with fixed seeds), each fitted automatically and with given
points (8 truth landmarks a user would click, with 1 mm of noise from a fixed seed), every fit's
vertices, uv, bound and landmarks saved to one .npz; a later run compares against it. --real adds
real scans (fitted automatically).

    OPENBLAS_NUM_THREADS=1 python tools/compare_fits.py --work /tmp/compare --save /tmp/compare/before.npz
    OPENBLAS_NUM_THREADS=1 python tools/compare_fits.py --work /tmp/compare --compare /tmp/compare/before.npz

--compare prints, per scan and mode, the largest absolute difference of each array and exits 1 when any
differs beyond --tol (1e-9; NaN where the other is NaN counts as equal, NaN against a number as a
difference). The databases are made once under --work and reused.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

# (database name, make-db arguments): 4 full-resolution scans of each scanner
DATABASES = {
    "cyl": ["--n", "4", "--seed", "101", "--scanner", "cylindrical", "--resolution", "full"],
    "sl": ["--n", "4", "--seed", "102", "--scanner", "structured-light", "--resolution", "full"],
}
GIVEN_NAMES = ("en_l", "en_r", "ex_l", "ex_r", "prn", "ch_l", "ch_r", "gn")
GIVEN_NOISE_MM = 1.0
GIVEN_SEED = 7
ARRAYS = ("vertices", "uv", "bound", "landmarks")


def make_databases(work: Path) -> dict[str, Path]:
    """{name: database folder} under work, made with `facefit make-db --workers 1` when missing."""
    from facefit.cli import main as facefit_main

    out = {}
    for name, args in DATABASES.items():
        db = work / name
        if not (db / "catalog.sqlite").is_file():
            rc = facefit_main(["make-db", "--out", str(db), "--workers", "1", *args])
            if rc != 0:
                raise SystemExit(f"facefit make-db {' '.join(args)} failed (exit {rc})")
        out[name] = db
    return out


def given_points(db: Path, scan_id: str, rng: np.random.Generator) -> dict:
    """The truth landmarks GIVEN_NAMES of a scan (scan frame, mm) with GIVEN_NOISE_MM of isotropic noise."""
    from facefit.io import read_landmarks

    lms, units = read_landmarks(db / "truth" / scan_id / "landmarks.json")
    assert units == "mm", units
    return {n: np.asarray(lms[n], np.float64) + rng.normal(0.0, GIVEN_NOISE_MM, 3) for n in GIVEN_NAMES}


def run_fits(work: Path, real: list[Path]) -> dict[str, np.ndarray]:
    """{"<db>/<id>/<mode>/<array>": array} of every fit (mode auto or given), and "real/<name>/auto/..."
    of each real scan in `real` (automatic: its own markup is not the model's names)."""
    from facefit.errors import FacefitError
    from facefit.io import read_scan
    from facefit.register.fit import fit_scan

    out: dict[str, np.ndarray] = {}

    def keep(key: str, fit) -> None:
        """Run fit() and keep its arrays; a fit refused with a FacefitError ("no face found: ...") is kept as
        its message, so that a refusal before and after compares equal and one on one side only differs."""
        try:
            res = fit()
        except FacefitError as exc:
            out[f"{key}/refused"] = np.array(str(exc))
            print(f"{key}: refused: {exc}", file=sys.stderr)
            return
        out[f"{key}/vertices"] = np.asarray(res.vertices, np.float64)
        out[f"{key}/uv"] = np.asarray(res.uv, np.float64)
        out[f"{key}/bound"] = np.asarray(res.bound, bool)
        out[f"{key}/landmarks"] = np.stack([res.landmarks[n] for n in sorted(res.landmarks)])
        out[f"{key}/landmark_names"] = np.array(sorted(res.landmarks))
        print(f"{key}: {int(res.bound.sum())} bound, face {res.report['face_bound_fraction']:.3f}, "
              f"{res.report['seconds']['total']:.2f} s", file=sys.stderr)

    rng = np.random.default_rng(GIVEN_SEED)
    no_prior = _without_prior()
    for name, db in make_databases(work).items():
        for i, scan_dir in enumerate(sorted((db / "scans").iterdir())):
            scan, _ = read_scan(scan_dir / "scan.obj", units="mm")
            given = given_points(db, scan_dir.name, rng)
            for mode, landmarks in (("auto", None), ("given", given)):
                keep(f"{name}/{scan_dir.name}/{mode}", lambda: fit_scan(scan, landmarks))
            if i == 0:  # the other paths on one scan of each kind: the paper's method, no shape prior
                keep(f"{name}/{scan_dir.name}/paper", lambda: fit_scan(scan, None, method="paper"))
                keep(f"{name}/{scan_dir.name}/paper-given", lambda: fit_scan(scan, given, method="paper"))
                keep(f"{name}/{scan_dir.name}/noprior", lambda: fit_scan(scan, None, cfg=no_prior))
            if i < 2 and name == "cyl":  # a one-sided cut (the search's one-sided handling, maybe the retry)
                keep(f"{name}/{scan_dir.name}/half", lambda: fit_scan(half_face(db, scan_dir.name, scan)))
    for path in real:
        scan, _ = read_scan(path)  # in mm
        keep(f"real/{path.stem}/auto", lambda: fit_scan(scan))
    return out


def _without_prior() -> dict:
    """The configuration with the shape prior off (its key in either layout: flat or per step)."""
    from facefit.config import load_config

    cfg = load_config()
    if "prior_enabled" in cfg["register"]:
        cfg["register"]["prior_enabled"] = False
    else:
        cfg["register"]["prior"]["enabled"] = False
    return cfg


def half_face(db: Path, scan_id: str, scan):
    """What a camera 65 degrees to the subject's left sees of the scan (the truth pose gives the face's
    forward and up directions)."""
    from facefit.generic import load_generic_head
    from facefit.io import read_mesh
    from facefit.mesh import procrustes
    from facefit.synth.scanner import visible_part

    head = load_generic_head()
    T = procrustes(head.vertices, read_mesh(db / "truth" / scan_id / "head.ply").vertices, scale=True)
    R = T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))
    fwd, up = R @ [0.0, 0.0, 1.0], R @ [0.0, 1.0, 0.0]
    a = np.radians(65.0)
    d = np.cos(a) * fwd + np.sin(a) * np.cross(up, fwd)
    return visible_part(scan, d, 0.1)


def max_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Largest absolute difference of two arrays; NaN at the same place counts as equal, NaN against a
    number (or a shape mismatch) as infinite."""
    if a.shape != b.shape:
        return float("inf")
    a, b = a.astype(np.float64), b.astype(np.float64)
    na, nb = np.isnan(a), np.isnan(b)
    if (na != nb).any():
        return float("inf")
    ok = ~na
    return float(np.abs(a[ok] - b[ok]).max()) if ok.any() else 0.0


def compare(before: dict, after: dict, tol: float) -> int:
    """Print the table of largest differences; 1 when any exceeds tol or a fit is missing."""
    keys = sorted({k.rsplit("/", 1)[0] for k in before} | {k.rsplit("/", 1)[0] for k in after})
    print(f"{'scan/mode':28s} " + " ".join(f"{a:>11s}" for a in ARRAYS))
    bad = 0
    for key in keys:
        refused = [d.get(f"{key}/refused") for d in (before, after)]
        if refused[0] is not None or refused[1] is not None:
            same = refused[0] is not None and refused[1] is not None and str(refused[0]) == str(refused[1])
            bad += not same
            print(f"{key:28s} refused {'on both sides alike' if same else 'on one side only: ' + str(refused)}"
                  + ("" if same else "  DIFFERS"))
            continue
        diffs = []
        for a in ARRAYS:
            k = f"{key}/{a}"
            diffs.append(max_difference(before[k], after[k]) if k in before and k in after else float("inf"))
        names_same = (f"{key}/landmark_names" in before and f"{key}/landmark_names" in after
                      and np.array_equal(before[f"{key}/landmark_names"], after[f"{key}/landmark_names"]))
        if not names_same:
            diffs[ARRAYS.index("landmarks")] = float("inf")
        flag = "" if max(diffs) <= tol else "  DIFFERS"
        bad += bool(flag)
        print(f"{key:28s} " + " ".join(f"{d:11.3g}" for d in diffs) + flag)
    print(f"{len(keys) - bad} of {len(keys)} fits identical within {tol:g}" + (f", {bad} differ" if bad else ""))
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, required=True, help="folder for the databases (made once, reused)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", type=Path, help="write every fit's arrays to this .npz")
    g.add_argument("--compare", type=Path, help="fit again and compare with this .npz")
    p.add_argument("--tol", type=float, default=1e-9, help="largest allowed absolute difference")
    p.add_argument("--real", type=Path, action="append", default=[],
                   help="a real scan to fit automatically too (repeatable), e.g. shared/real-scans/james/james.obj")
    args = p.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    if args.compare is not None and not args.compare.is_file():
        p.error(f"{args.compare} not found: make it first with --save")
    fits = run_fits(args.work, args.real)
    if args.save is not None:
        from facefit.pipeline.cache import atomic_path

        with atomic_path(args.save) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **fits)
        print(f"wrote {len(fits)} arrays to {args.save}", file=sys.stderr)
        return 0
    z = np.load(args.compare, allow_pickle=False)
    return compare({k: z[k] for k in z.files}, fits, args.tol)


if __name__ == "__main__":
    sys.exit(main())
