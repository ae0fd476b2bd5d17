#!/usr/bin/env python
"""Wall time of the whole `facefit fit` command (a fresh process: interpreter, imports, reading,
fit, writing), the current code against a reference version, in ONE run, on a 150k-vertex scan and
the same scan subdivided to ~2.5M vertices, a simulated structured-light scan (`sl`), and on the real
scan james (and james subdivided).

    python tools/bench_fit_wall.py --work /tmp/fitwall [--reference b3b5187] [--current HEAD] [--repeat 3]
        [--large-repeat 2] [--modes given automatic] [--scans sim sim_dense sl james james_dense]
        [--james ../shared/real-scans/james] [--out docs/fit_speed.md]

The reference is a `git worktree` of the given commit (made in WORK/ref), run with PYTHONPATH pointing
at it; the current code is this script's checkout. The two versions alternate run by run, so a
shared machine's load weighs on both alike: the ratios are the figures to read, the seconds depend
on the load (printed). For each scan and mode: the median wall seconds of each version, their
ratio, the CPU seconds (user + system: less dependent on the load), the large/small ratio of each version, and the fitted landmarks (every model landmark of
landmarks.json) compared: the current fit of the dense scan (decimated inside) against the
reference's fit of the same dense scan (full resolution) and against the current fit of the
original scan; on the simulated scan, each fit's mean distance to the truth landmarks.
Given mode passes 8 points (eye corners, mouth corners, nose tip, stomion): from the simulation's
truth, or james' 68-point markup matched to those Farkas names.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

GIVEN = ("en_l", "en_r", "ex_l", "ex_r", "ch_l", "ch_r", "prn", "sto")
# the head's sides and top: a frontal or hairy scan leaves them to the model, and the fit moves them
# by millimetres between two resolutions of one scan whatever the method; the rest is the inner face
OUTER = ("t_l", "t_r", "v", "zy_l", "zy_r", "go_l", "go_r")


def git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO), *args], check=True, capture_output=True, text=True).stdout.strip()


def reference_tree(work: Path, commit: str, name: str = "ref") -> Path:
    """WORK/name: a detached git worktree of commit (made once, moved to commit when it is elsewhere)."""
    ref = work / name
    full = git("rev-parse", commit)
    if ref.is_dir():
        have = subprocess.run(["git", "-C", str(ref), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
        if have != full:
            subprocess.run(["git", "-C", str(ref), "checkout", "-q", "--detach", full], check=True)
        return ref
    git("worktree", "add", "--detach", str(ref), full)
    return ref


def population_scans(work: Path, n: int) -> dict:
    """{"pop<i>": scan entry} for n full-resolution simulated subjects (make-db --n n --seed 1 in
    WORK/db_pop): one scan says little of a stage whose work depends on the face (the pose search's
    cascade runs on some subjects only)."""
    from facefit.pipeline.cache import atomic_write_json

    db = work / "db_pop"
    if not all((db / "scans" / f"s{i:04d}").is_dir() for i in range(n)):
        subprocess.run([sys.executable, "-m", "facefit.cli", "make-db", "--out", str(db), "--n", str(n), "--workers", "1",
                        "--seed", "1"], check=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    out = {}
    for i in range(n):
        sid = f"s{i:04d}"
        truth = json.loads((db / "truth" / sid / "landmarks.json").read_text())["landmarks"]
        truth = {k: np.asarray(v, float) for k, v in truth.items()}
        given = work / "scans" / f"pop{i}_given.json"
        atomic_write_json(given, {"units": "mm", "landmarks": {g: truth[g].tolist() for g in GIVEN}})
        scan = next(p for p in (db / "scans" / sid).glob("scan.*") if p.suffix in (".obj", ".ply"))
        out[f"pop{i}"] = {"scan": scan, "truth": truth, "given": given}
    return out


def make_scans(work: Path, james: Path | None, large_times: int, james_times: int) -> dict:
    """{label: {"scan", "truth" (landmarks dict or None), "given" (landmarks file)}} in WORK/scans."""
    from facefit.io import read_scan, write_mesh
    from facefit.mesh import Mesh
    from facefit.pipeline.cache import atomic_write_json
    from facefit.register.decimate import subdivide_midpoint

    out = work / "scans"
    out.mkdir(parents=True, exist_ok=True)
    db = work / "db"
    if not (db / "scans" / "s0000").is_dir():
        subprocess.run([sys.executable, "-m", "facefit.cli", "make-db", "--out", str(db), "--n", "1", "--workers", "1"],
                       check=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    truth = json.loads((db / "truth" / "s0000" / "landmarks.json").read_text())["landmarks"]
    truth = {k: np.asarray(v, float) for k, v in truth.items()}
    sim_given = out / "sim_given.json"
    atomic_write_json(sim_given, {"units": "mm", "landmarks": {n: truth[n].tolist() for n in GIVEN}})
    small = next(p for p in (db / "scans" / "s0000").glob("scan.*") if p.suffix in (".obj", ".ply"))
    scans = {"sim": {"scan": small, "truth": truth, "given": sim_given}}

    def dense(src: Path, dst: Path, times: int) -> Path:
        if not dst.is_file():
            mesh, _ = read_scan(src)
            V, F, T = subdivide_midpoint(mesh.vertices, mesh.faces, mesh.uv, times)
            write_mesh(dst, Mesh(V, F, uv=T, texture=mesh.texture), units="mm")  # binary PLY, uv, TextureFile
        return dst

    scans["sim_dense"] = {"scan": dense(small, out / "sim_dense.ply", large_times), "truth": truth, "given": sim_given}
    # a frontal structured-light scan (one side of the head, ~100k vertices) of another subject
    db_sl = work / "db_sl"
    if not (db_sl / "scans" / "s0000").is_dir():
        subprocess.run([sys.executable, "-m", "facefit.cli", "make-db", "--out", str(db_sl), "--n", "1", "--workers", "1",
                        "--scanner", "structured-light", "--seed", "5"], check=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    truth_sl = json.loads((db_sl / "truth" / "s0000" / "landmarks.json").read_text())["landmarks"]
    truth_sl = {k: np.asarray(v, float) for k, v in truth_sl.items()}
    sl_given = out / "sl_given.json"
    atomic_write_json(sl_given, {"units": "mm", "landmarks": {n: truth_sl[n].tolist() for n in GIVEN}})
    scans["sl"] = {"scan": next(p for p in (db_sl / "scans" / "s0000").glob("scan.*") if p.suffix in (".obj", ".ply")),
                   "truth": truth_sl, "given": sl_given}
    if james is not None:
        pts = np.asarray(json.loads((james / "james.ljson").read_text())["groups"]["LJSON"]["landmarks"]["points"], float)
        j_given = out / "james_given.json"
        atomic_write_json(j_given, {"units": "mm", "landmarks": {n: p.tolist() for n, p in james_markup(pts).items()}})
        scans["james"] = {"scan": james / "james.obj", "truth": None, "given": j_given}
        if james_times:
            scans["james_dense"] = {"scan": dense(james / "james.obj", out / "james_dense.ply", james_times),
                                    "truth": None, "given": j_given}
    return scans


def james_markup(points: np.ndarray) -> dict:
    """The GIVEN Farkas points from james' 68 markup points (68, 3), menpo's order: eye groups 17-22
    and 23-28 (corners at 0 and 3 of each), outer mouth corners 48 and 54, nose tip 37, stomion the
    mean of the inner lip midpoints 62 and 66. Sides from the geometry: the subject's left is up x forward."""
    eyes = [points[17:23], points[23:29]]
    mouth = points[48:68].mean(0)
    eye_mid = (eyes[0].mean(0) + eyes[1].mean(0)) / 2
    up = eye_mid - mouth
    fwd = np.cross(eyes[0].mean(0) - eyes[1].mean(0), up)
    if (points[37] - (eye_mid + mouth) / 2) @ fwd < 0:
        fwd = -fwd
    left = np.cross(up, fwd)
    out = {"prn": points[37], "sto": points[[62, 66]].mean(0)}
    for e in eyes:
        side = "l" if (e.mean(0) - eye_mid) @ left > 0 else "r"
        inner = min((0, 3), key=lambda k: np.linalg.norm(e[k] - eye_mid))
        out[f"en_{side}"], out[f"ex_{side}"] = e[inner], e[3 - inner]
    for i in (48, 54):
        out[f"ch_{'l' if (points[i] - mouth) @ left > 0 else 'r'}"] = points[i]
    return out


def run_fit(tree: Path, scan: Path, out: Path, given: Path | None) -> tuple[float, float, dict, dict]:
    """`python -m facefit.cli fit scan --out out [--landmarks given]` with PYTHONPATH=tree: (wall s,
    CPU s (user + system of the process: less dependent on the machine's load), landmarks
    {name: (3,)}, report)."""
    cmd = [sys.executable, "-m", "facefit.cli", "fit", str(scan), "--out", str(out)]
    if given is not None:
        cmd += ["--landmarks", str(given)]
    env = {**os.environ, "PYTHONPATH": str(tree), "OPENBLAS_NUM_THREADS": "1"}
    # as a user's install: compiled modules cached (with PYTHONDONTWRITEBYTECODE set, every start
    # compiles facefit's ~50 modules again, 0.2 s); the untimed warm-up run writes them
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(tree))
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    if proc.returncode != 0:
        raise SystemExit(f"bench_fit_wall: {' '.join(cmd)} (PYTHONPATH={tree}) failed: {proc.stderr.strip()[-400:]}")
    lm = json.loads((out / "landmarks.json").read_text())
    k = {"mm": 1.0, "cm": 10.0, "m": 1000.0}[lm["units"]]
    return wall, cpu, {n: np.asarray(p) * k for n, p in lm["landmarks"].items()}, json.loads((out / "report.json").read_text())


def landmark_distance(a: dict, b: dict, names=None) -> tuple[float, float]:
    """(mean, max) mm over the landmarks both have (or names)."""
    names = [n for n in (names or a) if n in a and n in b]
    d = np.array([np.linalg.norm(a[n] - b[n]) for n in names])
    return float(d.mean()), float(d.max())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, required=True, help="work folder (database, dense scans, reference worktree, fits)")
    p.add_argument("--reference", default="b3b5187", help="commit of the reference version (default: b3b5187)")
    p.add_argument("--current", help="run this commit (a worktree in WORK/cur) as the current version instead of this "
                                     "checkout, which can then change while the benchmark runs")
    p.add_argument("--repeat", type=int, default=3, help="runs per version on the small scans (median)")
    p.add_argument("--large-repeat", type=int, default=2, help="runs per version on the dense scans (median)")
    p.add_argument("--modes", nargs="+", default=["given", "automatic"], choices=["given", "automatic"])
    p.add_argument("--subdivide", type=int, default=2, help="midpoint subdivisions of the simulated scan (2: 158k -> 2.5M vertices)")
    p.add_argument("--james", type=Path, default=None, help="the real scan's folder (james.obj, james.ljson)")
    p.add_argument("--james-subdivide", type=int, default=4, help="midpoint subdivisions of james (4: 6.4k -> 1.6M vertices; 0: none)")
    p.add_argument("--scans", nargs="+", choices=["sim", "sim_dense", "sl", "james", "james_dense"],
                   help="time only these scans (default: all that are made)")
    p.add_argument("--population", type=int, default=0,
                   help="also time this many other simulated 150k-vertex subjects (labels pop0, pop1, ...; "
                        "--population-repeat runs each) and give the medians over them")
    p.add_argument("--population-repeat", type=int, default=1, help="runs per version on each population scan")
    p.add_argument("--out", type=Path, help="write the markdown table here")
    p.add_argument("--only-make-scans", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    ref = None if args.only_make_scans else reference_tree(work, args.reference)
    current = reference_tree(work, args.current, "cur") if args.current and not args.only_make_scans else REPO
    head = git("rev-parse", "--short", args.current or "HEAD")
    dirty = not args.current and bool(git("status", "--porcelain", "--untracked-files=no"))
    james = args.james.resolve() if args.james else None
    if not args.only_make_scans:
        # the scans are made in a process of their own: a child's peak memory (ru_maxrss, in report.json)
        # starts from its parent's, which would otherwise hold the dense scans
        subprocess.run([sys.executable, __file__, "--only-make-scans", *(argv if argv is not None else sys.argv[1:])],
                       check=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    scans = make_scans(work, james, args.subdivide, args.james_subdivide)  # made: only looked up
    if args.scans:
        scans = {k: v for k, v in scans.items() if k in args.scans}
    if args.population:
        (work / "scans").mkdir(parents=True, exist_ok=True)
        scans.update(population_scans(work, args.population))
    if args.only_make_scans:
        return 0
    load_start = os.getloadavg()
    versions = {"current": current, "reference": ref}
    first = next(iter(scans.values()))
    for v, tree in versions.items():  # untimed: compiles the modules, builds the caches (shape prior)
        run_fit(tree, first["scan"], work / "fits" / f"warmup_{v}", None)
    rows = {}
    for label, s in scans.items():
        n_vertices = None
        for mode in args.modes:
            given = s["given"] if mode == "given" else None
            repeat = (args.large_repeat if "dense" in label else
                      args.population_repeat if label.startswith("pop") else args.repeat)
            walls = {v: [] for v in versions}
            cpus = {v: [] for v in versions}
            fits = {}
            for r in range(repeat):
                order = list(versions) if r % 2 == 0 else list(versions)[::-1]  # alternate who runs first
                for v in order:
                    wall, cpu, lms, rep = run_fit(versions[v], s["scan"], work / "fits" / f"{label}_{mode}_{v}", given)
                    walls[v].append(wall)
                    cpus[v].append(cpu)
                    fits[v] = (lms, rep)
                    n_vertices = rep.get("scan_vertices", n_vertices)
            row = {"vertices": n_vertices, "load": os.getloadavg()[0], "wall": {v: float(np.median(w)) for v, w in walls.items()},
                   "cpu": {v: float(np.median(c)) for v, c in cpus.items()}, "walls": walls, "landmarks": {v: f[0] for v, f in fits.items()},
                   "seconds": {v: f[1].get("seconds", {}) for v, f in fits.items()},
                   "scan_resolution": fits["current"][1].get("scan_resolution"),
                   "peak_mb": {v: f[1].get("peak_memory_mb") for v, f in fits.items()}}
            if s["truth"] is not None:
                row["truth_mm"] = {v: landmark_distance(f[0], s["truth"])[0] for v, f in fits.items()}
            rows[(label, mode)] = row
            print(f"{label} {mode}: current {row['wall']['current']:.2f} s, reference {row['wall']['reference']:.2f} s "
                  f"(x{row['wall']['reference'] / row['wall']['current']:.2f}), load {os.getloadavg()[0]:.1f}",
                  file=sys.stderr)
    load_end = os.getloadavg()

    L = ["# `facefit fit` wall time, start-up included", "",
         f"Measured by `{' '.join(['python', 'tools/bench_fit_wall.py'] + [shlex.quote(a) for a in (argv or sys.argv[1:])])}`: "
         f"current {head}{' + uncommitted changes' if dirty else ''} against reference {args.reference}, "
         f"{platform.machine()}, {os.cpu_count()} cores shared with other work; load average "
         f"{load_start[0]:.1f} at the start, {load_end[0]:.1f} at the end. Medians of {args.repeat} runs per version "
         f"({args.large_repeat} on the dense scans), the versions alternating, after an untimed run of each "
         f"(compiled modules and caches in place, as in a user's install).", "",
         "| scan | mode | vertices | current s | reference s | reference / current | CPU s current / reference | reference / current CPU | load | peak MB current / reference | current landmarks vs truth mm | reference vs truth mm |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (label, mode), r in rows.items():
        t = r.get("truth_mm") or {}
        cur, ref_t = (f"{t[v]:.3f}" if v in t else "" for v in ("current", "reference"))
        L.append(f"| {label} | {mode} | {r['vertices']} | {r['wall']['current']:.2f} | {r['wall']['reference']:.2f} | "
                 f"{r['wall']['reference'] / r['wall']['current']:.2f} | {r['cpu']['current']:.2f} / {r['cpu']['reference']:.2f} | "
                 f"{r['cpu']['reference'] / r['cpu']['current']:.2f} | {r['load']:.1f} | "
                 f"{r['peak_mb']['current']:.0f} / {r['peak_mb']['reference']:.0f} | {cur} | {ref_t} |")
    pop = {mode: [r for (label, m), r in rows.items() if label.startswith("pop") and m == mode] for mode in args.modes}
    if any(pop.values()):
        L += ["", f"Over the {args.population} population subjects (make-db --seed 1, full resolution; "
              f"{args.population_repeat} run(s) per version each), wall seconds:", "",
              "| mode | scans | vertices (median) | current median | current max | current at most 2.0 s | reference median | "
              "reference / current (medians) | CPU current / reference (medians) | current vs truth mm (median) |",
              "|---|---|---|---|---|---|---|---|---|---|"]
        for mode, rs in pop.items():
            if not rs:
                continue
            cur = np.array([r["wall"]["current"] for r in rs])
            refw = np.array([r["wall"]["reference"] for r in rs])
            L.append(f"| {mode} | {len(rs)} | {np.median([r['vertices'] for r in rs]):.0f} | {np.median(cur):.2f} | "
                     f"{cur.max():.2f} | {int((cur <= 2.0).sum())} of {len(rs)} | {np.median(refw):.2f} | "
                     f"{np.median(refw) / np.median(cur):.2f} | {np.median([r['cpu']['current'] for r in rs]):.2f} / "
                     f"{np.median([r['cpu']['reference'] for r in rs]):.2f} | "
                     f"{np.median([r['truth_mm']['current'] for r in rs]):.3f} |")
    L += ["", "Dense scan against the original (large / small wall time of each version; landmark distances, "
          "mean / max over every model landmark, and over the inner face: all but " + ", ".join(OUTER) + "; mm):", "",
          "| scan | mode | current large/small (CPU) | reference large/small (CPU) | current dense vs reference dense (full resolution) | inner face | current dense vs current original | inner face | reference dense vs reference original | inner face |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for (label, mode), r in rows.items():
        if not label.endswith("_dense") or (label[:-6], mode) not in rows:
            continue
        s = rows[(label[:-6], mode)]
        inner = [n for n in r["landmarks"]["current"] if n not in OUTER]
        pairs = [(r["landmarks"]["current"], r["landmarks"]["reference"]), (r["landmarks"]["current"], s["landmarks"]["current"]),
                 (r["landmarks"]["reference"], s["landmarks"]["reference"])]
        cells = " | ".join(f"{x[0]:.3f} / {x[1]:.3f} | {y[0]:.3f} / {y[1]:.3f}"
                           for x, y in ((landmark_distance(p, q), landmark_distance(p, q, inner)) for p, q in pairs))
        L.append(f"| {label} | {mode} | {r['wall']['current'] / s['wall']['current']:.2f} "
                 f"({r['cpu']['current'] / s['cpu']['current']:.2f}) | {r['wall']['reference'] / s['wall']['reference']:.2f} "
                 f"({r['cpu']['reference'] / s['cpu']['reference']:.2f}) | {cells} |")
    L += ["", "Steps of each version (report.json seconds of its last run; wall, so the load weighs on them; "
          "read_in_background: the child process's reading beside the imports, read then the wait left after them, "
          "and cleanup the child's when it made it):", ""]
    keys = ["imports", "read", "read_in_background", "decimate", "cleanup", "surface", "rigid", "shape_prior_load",
            "feature_points", "local_deformation", "full_resolution", "write"]
    L += ["| scan | mode | version | " + " | ".join(keys) + " |", "|---|---|---|" + "---|" * len(keys)]
    for (label, mode), r in rows.items():
        for v in versions:
            sec = r["seconds"][v]
            L.append(f"| {label} | {mode} | {v} | " + " | ".join(f"{sec[k]:.2f}" if k in sec else "" for k in keys) + " |")
    text = "\n".join(L) + "\n"
    print(text)
    if args.out:
        from facefit.pipeline.cache import atomic_write_text

        atomic_write_text(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
