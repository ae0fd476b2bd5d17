"""Feature points from the scan's geometry (register/shape_evidence.py): the nose tip and the subnasale
found on generated subjects' true surfaces against their truth landmarks, and reported as "geometry"
by a fit of an untextured scan."""
from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pytest

# the detectors' stated tolerances on a generated subject's true surface (mm from the truth landmark;
# each subject, and the mean over small_db's 3): prn the apex along 16 degrees below forward (measured
# 0.45, 2.22, 0.99 on them), sn the middle of the profile's run within 1 mm of the deepest behind the
# tip - lip chord (1.39, 0.46, 0.97; the default, the deepest bin, is for scans, whose profile misses the
# nose's underside: on a true surface its flat maximum puts it up to 3.5 mm off)
PRN_TOLERANCE_MM, PRN_MEAN_TOLERANCE_MM = 2.5, 1.5
SN_TOLERANCE_MM, SN_MEAN_TOLERANCE_MM = 2.0, 1.2
PRIOR_OFFSET_MM = 2.5  # the prior's points are moved this far off the truth


def _dense_truth(db, sid: str, edge_mm: float = 0.7, radius_mm: float = 40.0):
    """(Mesh of the subject's true head within radius_mm of its nose tip, split to edge_mm, {name: (3,)}
    truth landmarks, scan_from_subject (4, 4)), all in the scan frame."""
    import trimesh

    from facefit.io import read_landmarks, read_scan
    from facefit.mesh import Mesh

    truth, _ = read_scan(db / "truth" / sid / "head.ply", units="mm")
    tl, _ = read_landmarks(db / "truth" / sid / "landmarks.json")
    near = np.linalg.norm(truth.vertices - np.asarray(tl["prn"]), axis=1) < radius_mm
    F = truth.faces[near[truth.faces].all(1)]
    used = np.unique(F)
    remap = np.full(len(truth.vertices), -1)
    remap[used] = np.arange(len(used))
    v, f = trimesh.remesh.subdivide_to_size(truth.vertices[used], remap[F], edge_mm)
    pose = np.array(json.loads((db / "truth" / sid / "pose.json").read_text())["scan_from_subject"])
    return Mesh(np.asarray(v, np.float64), np.asarray(f, np.int64)), {k: np.asarray(p) for k, p in tl.items()}, pose


@pytest.fixture(scope="module")
def shape_cfg():
    from facefit.config import load_config, section
    from facefit.register.config import ShapeEvidenceConfig

    return section(load_config(), "register.shape_evidence", ShapeEvidenceConfig)


def test_apex_of_a_noisy_cap():
    """The quadric apex of a noisy spherical cap lies on the cap's true apex along the direction,
    closer than the single highest noisy sample."""
    from facefit.register.shape_evidence import apex_along, tip_direction

    rng = np.random.default_rng(1)
    d = tip_direction(16.0)
    centre, r = np.array([0.0, 5.0, 2.0]), 8.0
    u = rng.normal(size=(4000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u = u[u @ d > 0.8]
    P = centre + r * u + rng.normal(0.0, 0.15, (len(u), 3)) * u
    apex = apex_along(P, d, 1.5)
    truth = centre + r * d
    assert np.linalg.norm(apex - truth) < 0.3
    assert np.linalg.norm(apex - truth) < np.linalg.norm(P[np.argmax(P @ d)] - truth)


def test_detectors_on_generated_subjects(small_db, shape_cfg):
    """On each generated subject's true surface, with the prior's points 2.5 mm off, the nose tip and
    the subnasale are found within their tolerances and accepted, on average closer than the prior."""
    from facefit.generic import load_generic_head
    from facefit.mesh import apply_transform
    from facefit.register.shape_evidence import shape_evidence

    head = load_generic_head()
    lm = head.points("landmarks")
    rng = np.random.default_rng(2)
    sids = sorted(p.name for p in (small_db / "truth").iterdir())
    assert len(sids) >= 3
    errors: dict = {"prn": [], "sn": []}
    for sid in sids:
        mesh, tl, pose = _dense_truth(small_db, sid)
        base = apply_transform(pose, head.vertices)  # the generic head in the subject's pose: a "prior fit"
        for n in ("prn", "sn", "ls"):
            step = rng.normal(size=3)
            base[lm[n]] = tl[n] + PRIOR_OFFSET_MM * step / np.linalg.norm(step)
        used, dets = shape_evidence(mesh, pose, base, head, dataclasses.replace(shape_cfg, sn_plateau_mm=1.0))
        got = {d.name: d for d in dets}
        assert set(got) == {"prn", "sn"}, (sid, got)
        for n, tol in (("prn", PRN_TOLERANCE_MM), ("sn", SN_TOLERANCE_MM)):
            assert got[n].accepted, (sid, n, got[n].why)
            err = float(np.linalg.norm(used[n] - tl[n]))
            assert err < tol, (sid, n, err)
            errors[n].append(err)
    assert np.mean(errors["prn"]) < PRN_MEAN_TOLERANCE_MM < PRIOR_OFFSET_MM, errors
    assert np.mean(errors["sn"]) < SN_MEAN_TOLERANCE_MM < PRIOR_OFFSET_MM, errors


def test_flat_surface_finds_no_nose(shape_cfg):
    """A plane has no tip: its highest point along the tip direction lies on the window's rim, so the
    nose tip is refused, and the subnasale with it."""
    from facefit.generic import load_generic_head
    from facefit.mesh import Mesh
    from facefit.register.shape_evidence import shape_evidence

    head = load_generic_head()
    lm = head.points("landmarks")
    gx, gy = np.meshgrid(np.linspace(-40, 40, 161), np.linspace(-60, 60, 241))
    tip = head.vertices[lm["prn"]]
    V = np.stack([gx.ravel() + tip[0], gy.ravel() + tip[1], np.full(gx.size, tip[2])], 1)
    used, dets = shape_evidence(Mesh(V, np.zeros((0, 3), np.int64)), np.eye(4), head.vertices.copy(), head, shape_cfg)
    assert not used
    assert not any(d.accepted for d in dets)


@pytest.fixture(scope="module")
def untextured_fits(small_db):
    """Automatic fits of s0000's true face (110 mm around the nose tip, split to 1.2 mm edges; no
    texture: no colour evidence), with the geometric evidence on and off."""
    from facefit.config import load_config
    from facefit.register.fit import fit_scan

    mesh, tl, _ = _dense_truth(small_db, "s0000", edge_mm=1.2, radius_mm=110.0)
    cfg = load_config()
    off = copy.deepcopy(cfg)
    off["register"]["shape_evidence"]["enabled"] = False
    return fit_scan(mesh, cfg=cfg), fit_scan(mesh, cfg=off), tl


def test_report_says_geometry(untextured_fits):
    """feature_points.sources names "geometry" for the nose tip and subnasale of an untextured scan, the
    report lists the geometric detections, and without the step they come from the prior."""
    on, off, tl = untextured_fits
    src = on.report["feature_points"]["sources"]
    assert src["prn"] == "geometry" and src["sn"] == "geometry", src
    geo = on.report["evidence"]["geometry_detections"]
    assert geo["prn"]["used"] and geo["sn"]["used"], geo
    assert on.report["evidence"]["sources"] == {"prn": "geometry", "sn": "geometry"}
    src_off = off.report["feature_points"]["sources"]
    assert "geometry" not in src_off.values(), src_off
    # the fitted tip follows its detection onto the truth
    assert np.linalg.norm(on.landmarks["prn"] - tl["prn"]) < PRN_MEAN_TOLERANCE_MM


def test_combine_weights_by_confidence():
    """A landmark found in colour and in geometry gets the confidence-weighted mean, named both."""
    from facefit.register.evidence import Detection
    from facefit.register.shape_evidence import combine

    c = {"ch_l": np.array([0.0, 0.0, 0.0]), "ls": np.array([1.0, 1.0, 1.0])}
    g = {"ch_l": np.array([3.0, 0.0, 0.0]), "prn": np.array([5.0, 5.0, 5.0])}
    cd = [Detection("ch_l", c["ch_l"], 0.5, 0.0, True, "colour", ""), Detection("ls", c["ls"], 0.9, 0.0, True, "colour", "")]
    gd = [Detection("ch_l", g["ch_l"], 1.0, 0.0, True, "geometry", ""), Detection("prn", g["prn"], 0.8, 0.0, True, "geometry", "")]
    points, sources = combine(c, cd, g, gd)
    assert sources == {"ch_l": "colour+geometry", "ls": "colour", "prn": "geometry"}
    assert np.allclose(points["ch_l"], [2.0, 0.0, 0.0])
    assert np.allclose(points["prn"], g["prn"]) and np.allclose(points["ls"], c["ls"])


def test_coarse_crop_is_split():
    """A coarse mesh (4 mm edges, as james's 4.3 mm) is split by midpoints until its median edge is
    under max_edge_mm, on the same surface; a fine one is left as it is."""
    from facefit.register.shape_evidence import densified

    gx, gy = np.meshgrid(np.arange(0.0, 41.0, 4.0), np.arange(0.0, 41.0, 4.0))
    V = np.stack([gx.ravel(), gy.ravel(), 0.1 * gx.ravel()], 1)
    i = (np.arange(10)[None, :] + 11 * np.arange(10)[:, None]).ravel()
    F = np.concatenate([np.stack([i, i + 1, i + 12], 1), np.stack([i, i + 12, i + 11], 1)])
    V2, F2 = densified(V, F, 1.5)
    e = np.linalg.norm(V2[F2] - V2[np.roll(F2, 1, axis=1)], axis=2)
    assert np.median(e) < 1.5 and len(F2) == 16 * len(F)
    assert np.allclose(V2[:, 2], 0.1 * V2[:, 0])  # still the same plane
    V3, F3 = densified(V2, F2, 1.5)
    assert len(F3) == len(F2)
