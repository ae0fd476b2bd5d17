#!/usr/bin/env python3
"""Benchmark of the shape model (issue 13): build time, interpolation at the examples, held-out error
(the paper's RBF beside a linear regression and a ridge regression, same split), control (one
measurement set, refined and not), speed of one new face shape, and the fits' measurements against
the simulated truth.

    python tools/bench_model.py DB [--held-out 0.2] [--seed 0] [--control 40] [--start FIT] [--unseen DB2] [--json FILE]

DB: a database after `facefit register` (DB/truth is used when present).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def _linear(Q: np.ndarray, A: np.ndarray, ridge: float = 0.0):
    """Affine least squares A ~ [1, Q] W (Blanz and Vetter's attribute direction, all attributes at once);
    ridge on the non-constant part, Q standardised. Returns predict(Qnew)."""
    mu, sd = Q.mean(0), Q.std(0) + 1e-12
    X = np.hstack([np.ones((len(Q), 1)), (Q - mu) / sd])
    R = ridge * np.eye(X.shape[1])
    R[0, 0] = 0.0
    W = np.linalg.solve(X.T @ X + R, X.T @ A)
    return lambda q: np.hstack([np.ones((len(q), 1)), (q - mu) / sd]) @ W


def held_out(heads, ids, cfg, frac, seed, out, unseen=None, key="held_out"):
    """Fits left out of the model synthesised from their measurements, per-vertex error per region,
    for several maps from measurements to coefficients; `unseen` (k, n, 3): test on these heads
    instead (another population), with the model built from all of `heads`."""
    from facefit.model.shape_model import ShapeModel

    rng = np.random.default_rng(seed)
    order = rng.permutation(len(ids))
    n_test = 0 if unseen is not None else max(1, int(round(frac * len(ids))))
    test, train = order[:n_test], order[n_test:]
    test_heads = heads[test] if unseen is None else unseen
    model = ShapeModel.build(heads[train], [ids[i] for i in train], cfg)
    Qtest = model.measurer.measure_batch(test_heads)
    res = {"train": int(len(train)), "test": int(len(test_heads))}
    for name, reg in model.regions.items():
        rows = reg.rows
        truth = test_heads[:, reg.vertices]  # (t, n_F, 3)
        qn_train = model.measurements[:, rows] / model.measurement_max[rows]
        qn_test = Qtest[:, rows] / model.measurement_max[rows]
        preds = {"rbf (paper)": reg.rbf(qn_test)}
        preds["linear (Blanz-Vetter)"] = _linear(qn_train, reg.coefficients)(qn_test)
        # ridge strength by leave-one-out on the training set (a few candidates)
        best = None
        for lam in (0.1, 1.0, 10.0, 100.0):
            errs = []
            for i in range(0, len(train), max(1, len(train) // 30)):
                keep = np.ones(len(train), bool)
                keep[i] = False
                p = _linear(qn_train[keep], reg.coefficients[keep], lam)(qn_train[i:i + 1])
                errs.append(np.linalg.norm((p - reg.coefficients[i:i + 1]) @ reg.basis))
            if best is None or np.mean(errs) < best[0]:
                best = (np.mean(errs), lam)
        preds[f"ridge (lambda {best[1]:g})"] = _linear(qn_train, reg.coefficients, best[1])(qn_test)
        from facefit.rbf import RBFInterpolator

        preds["rbf smoothed (0.01)"] = RBFInterpolator("multiquadric", affine=True, smoothing=0.01).fit(
            qn_train, reg.coefficients)(qn_test)
        refined = []
        pad = model.config["range_margin"] * model.measurement_range
        lo, hi = model.measurement_min - pad, model.measurement_max + pad
        for t in range(len(test_heads)):
            # the whole method: every measurement of the feature requested from the average head (clipped
            # into the range synthesize accepts)
            syn = model.synthesize({model.names[j]: float(np.clip(Qtest[t, j], lo[j], hi[j])) for j in rows})
            refined.append(syn.vertices[reg.vertices])
        direct = {"rbf + refinement (all of the feature's measurements set)": np.array(refined)}
        proj = np.array([reg.project(t) for t in truth])
        preds["projection (lower bound)"] = proj
        preds["mean shape"] = np.zeros_like(proj)
        res[name] = {}
        shapes_of = {label: reg.mean[None] + (a @ reg.basis).reshape(len(test_heads), -1, 3) for label, a in preds.items()}
        shapes_of.update(direct)
        for label, shapes in shapes_of.items():
            e = np.linalg.norm(shapes - truth, axis=2).mean(1)  # mean per-vertex error per test head
            res[name][label] = {"mean_mm": round(float(e.mean()), 3), "median_mm": round(float(np.median(e)), 3),
                                "max_mm": round(float(e.max()), 3)}
    out[key] = res
    return model


def control(model, n, seed, out):
    """Every measurement of the model's features (or n of them) set alone to its database 10th and 90th
    percentile, from the average head: achieved - requested in % of the range; how far the others moved."""
    rng = np.random.default_rng(seed)
    names = [m.name for m in model.catalog if m.feature in model.regions]  # the controllable ones
    ctl = [model.index(n) for n in names]  # "the others" are the other measurements of the model's features
    if n and n < len(names):
        names = [names[i] for i in sorted(rng.choice(len(names), n, replace=False))]
    R = model.measurement_range
    rows = {"refined": [], "rbf alone": []}
    moved = {"refined": [], "rbf alone": []}
    gave, times = 0, []
    for name in names:
        j = model.index(name)
        for pct in (10, 90):
            v = float(np.percentile(model.measurements[:, j], pct))
            for label, refine in (("refined", True), ("rbf alone", False)):
                s = model.synthesize({name: v}, refine=refine)
                a = np.array([s.achieved[k] for k in model.names])
                q0 = np.array([s.start_values[k] for k in model.names])
                rows[label].append(abs(a[j] - v) / R[j] * 100)
                others = (np.abs(a - q0) / R * 100)[[k for k in ctl if k != j]]
                moved[label].append(others)
                if refine:
                    gave += any(s.gave_way.values())
                    times.append(s.seconds)
    res = {"requests": len(rows["refined"])}
    for label in rows:
        e = np.array(rows[label])
        m = np.concatenate(moved[label])
        per = np.array([np.median(x) for x in moved[label]])
        res[label] = {"error_pct_median": round(float(np.median(e)), 3), "error_pct_p90": round(float(np.percentile(e, 90)), 3),
                      "error_pct_max": round(float(e.max()), 3),
                      "others_moved_pct_median": round(float(np.median(m)), 3),
                      "others_moved_pct_p90": round(float(np.percentile(m, 90)), 3),
                      "others_moved_pct_max": round(float(m.max()), 3),
                      "others_moved_pct_median_of_medians": round(float(np.median(per)), 3)}
    res["refined"]["gave_way"] = int(gave)
    res["refined"]["requests_over_1pct"] = [f"{names[i // 2]} p{(10, 90)[i % 2]}: {e:.2f}%"
                                            for i, e in enumerate(rows["refined"]) if e > 1.0]
    res["refined"]["seconds_median"] = round(float(np.median(times)), 4)
    out["control"] = res


def control_from_people(model, heads, n_people, n_each, seed, out, key="control_from_people"):
    """Edits of particular people (--start): for n_people heads, n_each random measurements each set
    alone to the database's 10th or 90th percentile (whichever is farther from the person's value)."""
    rng = np.random.default_rng(seed + 1)
    R = model.measurement_range
    err, moved, gave, disp, secs = [], [], 0, [], []
    for i in rng.choice(len(heads), min(n_people, len(heads)), replace=False):
        V0 = heads[i]
        q0 = model.measure(V0)
        controllable = [j for j, m in enumerate(model.catalog) if m.feature in model.regions]
        for j in rng.choice(controllable, n_each, replace=False):
            lo, hi = np.percentile(model.measurements[:, j], [10, 90])
            v = float(lo if abs(lo - q0[j]) > abs(hi - q0[j]) else hi)
            s = model.synthesize({model.names[j]: v}, start=V0)
            a = np.array([s.achieved[k] for k in model.names])
            err.append(abs(a[j] - v) / R[j] * 100)
            moved.append(np.median((np.abs(a - q0) / R * 100)[[k for k in controllable if k != j]]))
            gave += any(s.gave_way.values())
            disp.append(float(np.linalg.norm(s.vertices - V0, axis=1).mean()))
            secs.append(s.seconds)
    out[key] = {"requests": len(err), "error_pct_median": round(float(np.median(err)), 3),
                "error_pct_max": round(float(np.max(err)), 3),
                "others_moved_pct_median_of_medians": round(float(np.median(moved)), 3),
                "others_moved_pct_p90_of_medians": round(float(np.percentile(moved, 90)), 3),
                "gave_way": int(gave), "mean_vertex_displacement_mm": round(float(np.mean(disp)), 3),
                "seconds_median": round(float(np.median(secs)), 4)}


def tangential_accuracy(model, heads, out, every: int = 4):
    """The tangential measurements (fixed curves found once on the mean head) against each head's own
    exact geodesic (potpourri3d's edge flips), and the mesh-edge path's, on every `every`-th fit."""
    import potpourri3d as pp3d

    from facefit.generic import load_generic_head
    from facefit.model.anthropometry import Measurer, measured_points

    head = load_generic_head()
    lm = measured_points(head)
    tang = [c for c in model.catalog if c.type == "tangential"]
    rows = [model.index(c.name) for c in tang]
    graph = Measurer(model.catalog, head, "graph", reference=model.mean_head)
    ex, ours, gr, secs = [], [], [], []
    for V in heads[::every]:
        t = time.perf_counter()
        solver = pp3d.EdgeFlipGeodesicSolver(V, head.faces)
        ex.append([np.linalg.norm(np.diff(solver.find_geodesic_path(lm[c.landmarks[0]], lm[c.landmarks[1]]), axis=0),
                                  axis=1).sum() for c in tang])
        secs.append(time.perf_counter() - t)
        ours.append(model.measure(V)[rows])
        gr.append(graph.measure(V)[rows])
    ex, ours, gr = np.array(ex), np.array(ours), np.array(gr)
    out["tangential_vs_exact_geodesic_mm"] = {
        "heads": len(ex), "exact_seconds_per_head": round(float(np.median(secs)), 4),
        **{c.name: {"ours_minus_exact_mean": round(float((ours[:, k] - ex[:, k]).mean()), 3),
                    "ours_minus_exact_max": round(float((ours[:, k] - ex[:, k]).max()), 3),
                    "edge_path_minus_exact_mean": round(float((gr[:, k] - ex[:, k]).mean()), 3)}
           for k, c in enumerate(tang)}}


def timing(model, out):
    name = "nose"
    reg = model.regions[name]
    q = model.measurements[0, reg.rows]
    model.shape_only(name, q)
    t = time.perf_counter()
    k = 2000
    for _ in range(k):
        model.shape_only(name, q)
    shape_ms = (time.perf_counter() - t) / k * 1000
    V = model.mean_head
    t = time.perf_counter()
    for _ in range(k):
        model.measure(V)
    measure_ms = (time.perf_counter() - t) / k * 1000
    v = float(np.percentile(model.measurements[:, model.index("nose.width")], 80))
    model.synthesize({"nose.width": v}, refine=False)
    t = time.perf_counter()
    for _ in range(200):
        model.synthesize({"nose.width": v}, refine=False)
    syn_ms = (time.perf_counter() - t) / 200 * 1000
    out["time"] = {"new_face_shape_ms (rbf + eigenmeshes + blend, one region)": round(shape_ms, 4),
                   "measure_one_head_ms": round(measure_ms, 4),
                   "synthesize_no_refine_ms (checks, start measurements, blend, achieved)": round(syn_ms, 3)}


def truth_comparison(db: Path, ids, heads, model, out, key="fit_vs_truth_pct_of_range"):
    """The fits' (heads (k, n, 3), ids) measurements against the simulated subjects' true heads
    (noise-free, same topology), in % of the model's database range."""
    from facefit.io import read_mesh

    truth = db / "truth"
    if not truth.is_dir():
        return
    keep, tru = [], []
    for k, i in enumerate(ids):
        p = truth / i / "head.ply"
        if p.is_file():
            tru.append(read_mesh(p).vertices)
            keep.append(k)
    if not tru:
        return
    Qt = model.measurer.measure_batch(np.stack(tru))
    Qf = model.measurer.measure_batch(heads[keep])
    err = np.abs(Qf - Qt) / model.measurement_range * 100
    by_type = {}
    for t in ("shortest", "axial", "tangential", "inclination", "angle"):
        cols = [j for j, m in enumerate(model.catalog) if m.type == t]
        by_type[t] = round(float(np.median(err[:, cols])), 2)
    worst = np.argsort(-np.median(err, 0))[:3]
    out[key] = {"median": round(float(np.median(err)), 2), "p90": round(float(np.percentile(err, 90)), 2),
                "by_type_median": by_type, "worst_median": {model.names[j]: round(float(np.median(err[:, j])), 2)
                                                            for j in worst}, "heads": len(keep)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("db")
    ap.add_argument("--held-out", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--control", type=int, default=0, help="measurements to set in the control test (0: all)")
    ap.add_argument("--start", help="also edit this fit (e.g. a real person's) 20 times")
    ap.add_argument("--unseen", help="a second registered database (a population the model and the registration's "
                    "prior have not seen): the model from all of DB tested on its fits")
    ap.add_argument("--json")
    args = ap.parse_args()
    from facefit.model.common import model_config
    from facefit.model.heads import load_fits
    from facefit.model.shape_model import ShapeModel

    cfg = model_config()
    out: dict = {}
    t = time.perf_counter()
    heads, ids, excluded = load_fits(args.db, cfg.min_confidence, progress=False)
    t_read = time.perf_counter() - t
    t = time.perf_counter()
    model = ShapeModel.build(heads, ids, cfg, excluded=excluded)
    t_build = time.perf_counter() - t
    out["build"] = {"fits_used": len(ids), "left_out": len(excluded), "read_s": round(t_read, 2), "build_s": round(t_build, 2),
                    "regions": {n: {"eigenmeshes": r.k, "of": r.n_components_all, "variance_kept": round(r.variance_kept, 4)}
                                for n, r in model.regions.items()}}
    worst = 0.0
    for name, reg in model.regions.items():
        for i in range(model.n_examples):
            got = model.region_shape(name, model.measurements[i, reg.rows])
            worst = max(worst, float(np.abs(got - reg.shape(reg.coefficients[i])).max()))
    out["interpolation_max_mm"] = worst
    truth_comparison(Path(args.db), ids, heads, model, out)
    try:
        tangential_accuracy(model, heads, out)
    except ImportError:
        print("bench_model: potpourri3d missing, the tangential accuracy is not measured", file=sys.stderr)
    timing(model, out)
    control(model, args.control, args.seed, out)
    control_from_people(model, heads, 20, 5, args.seed, out)
    if args.start:
        from facefit.model.heads import read_head

        control_from_people(model, read_head(args.start).model_vertices[None], 1, 20, args.seed, out,
                            key=f"control_from_{Path(args.start).name}")
    held_out(heads, ids, cfg, args.held_out, args.seed, out)
    if args.unseen:
        other, other_ids, other_excluded = load_fits(args.unseen, cfg.min_confidence, progress=False)
        held_out(heads, ids, cfg, 0.0, args.seed, out, unseen=other, key="unseen_population")
        out["unseen_population"]["left_out"] = len(other_excluded)
        truth_comparison(Path(args.unseen), other_ids, other, model, out["unseen_population"])
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
