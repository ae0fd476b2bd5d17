"""Feature points from the scan's geometry (register/shape_evidence.py): the nose tip and the subnasale
found on generated subjects' true surfaces against their truth landmarks (the nose tip against Farkas'
pronasale on the true surface, not the database's truth vertex), and reported as "geometry" by a fit of
an untextured scan."""
from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pytest

# the detectors' stated tolerances on a generated subject's true surface (mm from the truth landmark;
# each subject, and the mean over small_db's 3): prn the apex along the Frankfurt forward against
# Farkas' pronasale (measured 0.30, 0.31, 0.40 on them; their truth vertices lie 1.74, 0.49, 0.31 mm
# from it; the detector before, the apex 16 degrees below forward: 1.98, 2.50, 1.11), sn the middle of
# the profile's run within 1 mm of the deepest behind the tangent tip - lip chord (1.06, 0.58, 0.85; the
# default, the deepest bin, is for scans, whose profile misses the nose's underside: on a true surface
# its flat maximum puts it up to 3.5 mm off)
PRN_TOLERANCE_MM, PRN_MEAN_TOLERANCE_MM = 1.0, 0.7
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
    # tl["prn"] is Farkas' pronasale on the true surface (make-db's truth), not the generic's vertex
    return Mesh(np.asarray(v, np.float64), np.asarray(f, np.int64)), {k: np.asarray(p) for k, p in tl.items()}, pose


def test_the_truth_nose_tip_is_the_pronasale(small_db):
    """make-db writes Farkas' pronasale as the truth prn: in the subject's own Frankfurt frame it lies
    within 1 mm of the true surface's front-most point near the tip (split to 0.5 mm; the pronasale is
    a quadric's apex, not a sample), nearer than the generic's prn vertex, which the targets carry down
    the tip."""
    import trimesh

    from facefit.generic import load_generic_head
    from facefit.io import read_landmarks, read_scan
    from facefit.mesh import apply_transform

    head = load_generic_head()
    sid = sorted(p.name for p in (small_db / "truth").iterdir())[0]
    truth, _ = read_scan(small_db / "truth" / sid / "head.ply", units="mm")
    tl, _ = read_landmarks(small_db / "truth" / sid / "landmarks.json")
    to_head = head.head_frame(truth.vertices)
    V = apply_transform(to_head, truth.vertices)
    prn = apply_transform(to_head, np.asarray(tl["prn"])[None])[0]
    tv, _ = trimesh.remesh.subdivide_to_size(V, truth.faces, 0.5)
    near = np.asarray(tv)[np.linalg.norm(np.asarray(tv) - prn, axis=1) < 8.0]
    front = near[np.argmax(near[:, 2])]
    vertex = V[head.points("landmarks")["prn"]]
    assert np.linalg.norm(prn - front) < 1.0
    assert np.linalg.norm(vertex - front) > np.linalg.norm(prn - front) + 0.3  # the truth is not the vertex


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
        # sn by the tangent chord: from the pronasale the lip's front-most point misses s0000's by 3.7 mm
        used, dets = shape_evidence(mesh, pose, base, head, dataclasses.replace(shape_cfg, sn_plateau_mm=1.0, sn_chord="tangent"))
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
    # the fitted tip follows its detection onto the truth (Farkas' pronasale)
    assert np.linalg.norm(on.landmarks["prn"] - tl["prn"]) < 1.5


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


def _cap(centre: np.ndarray, r: float, spacing: float = 0.4) -> np.ndarray:
    """(k, 3) samples of the front half (z > centre's) of a sphere of radius r: a round nose tip."""
    n = int(4 * np.pi * r * r / spacing ** 2)
    i = np.arange(n) + 0.5
    phi, theta = np.arccos(1 - 2 * i / n), np.pi * (1 + 5 ** 0.5) * i  # a Fibonacci sphere
    u = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    return centre + r * u[u[:, 2] > 0]


def test_window_moves_onto_a_tip_beyond_it(shape_cfg):
    """A prior 5.7 mm below the pronasale (the window is 6 mm, its rim 1 mm): the highest point lies at
    the rim, the window moves onto it and the apex is found; without the moves it is refused."""
    from facefit.register.shape_evidence import nose_tip, tip_direction

    centre, r = np.array([0.0, 0.0, 0.0]), 10.0
    P = _cap(centre, r)
    d = tip_direction(0.0)
    apex = centre + r * d
    prior = P[np.argmin(np.linalg.norm(P - (centre + r * tip_direction(33.0)), axis=1))]
    assert 5.5 < np.linalg.norm(prior - apex) < shape_cfg.window_mm
    found, prominence, why = nose_tip(P, prior, d, shape_cfg)
    assert found is not None and np.linalg.norm(found - apex) < 0.3, (found, why)
    assert prominence > 0.5 and "window moves" in why
    still, _, why = nose_tip(P, prior, d, dataclasses.replace(shape_cfg, climb_steps=0))
    assert still is None and "rim" in why


def test_tip_direction_in_the_frankfurt_frame(shape_cfg):
    """The nose tip is the apex along the Frankfurt frame's forward axis, whatever the head frame's own
    pitch: a frame pitched 12 degrees finds the cap's point along its forward, not the head frame's."""
    from facefit.register.shape_evidence import shape_features

    centre, r = np.array([0.0, 0.0, 0.0]), 10.0
    P = _cap(centre, r)
    t = np.radians(12.0)
    fh = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(t), np.sin(t)], [0.0, -np.sin(t), np.cos(t)]])  # rows: x, y, z
    cfg = dataclasses.replace(shape_cfg, prn_pitch_deg=0.0, landmarks=["prn"])
    prior = {"prn": centre + [0.0, 0.0, r], "sn": centre + [0.0, -12.0, 2.0], "ls": centre + [0.0, -20.0, 4.0]}
    for frame, forward in ((None, np.array([0.0, 0.0, 1.0])), (fh, fh[2])):
        det = shape_features(P, None, prior, cfg, frame)[0]
        assert det.point is not None and np.linalg.norm(det.point - (centre + r * forward)) < 0.3, (frame, det)


def test_farkas_pronasale_is_the_front_most_point():
    """farkas_pronasale: the front-most point (along z) of a tilted ellipsoidal nose tip near a point
    on its lower slope, not that point."""
    import trimesh

    from facefit.register.shape_evidence import farkas_pronasale

    s = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    V = np.asarray(s.vertices) * [6.0, 8.0, 5.0]
    t = np.radians(30.0)
    R = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(t), -np.sin(t)], [0.0, np.sin(t), np.cos(t)]])
    V = V @ R.T
    slope = V[np.argmax(V @ np.array([0.0, -np.sin(np.radians(35.0)), np.cos(np.radians(35.0))]))]
    p = farkas_pronasale(V, np.asarray(s.faces), slope)
    w, A2 = R.T @ [0.0, 0.0, 1.0], np.array([36.0, 64.0, 25.0])
    front = R @ (A2 * w / np.sqrt(w @ (A2 * w)))  # the ellipsoid's exact front-most point
    assert np.linalg.norm(p - front) < 0.3 < np.linalg.norm(slope - front) - 1.0, (p, front, slope)


def test_subnasale_above_a_receding_lip(shape_cfg):
    """A short nose over a lip that slopes back without a bulge (james's profile): the lip's front-most
    point below the tip is the top of its window, on the nose's underside, and the chord to it has
    nothing behind it; the chord to where the line from the tip touches the lip finds the corner."""
    from facefit.register.shape_evidence import subnasale

    corners = np.array([[25.0, -5.0], [0.0, 20.0], [-12.0, 5.0], [-45.0, -7.0]])  # (y, z): bridge, tip, sn, lip
    t = np.linspace(0.0, 1.0, 60)
    yz = np.concatenate([a + t[:, None] * (b - a) for a, b in zip(corners[:-1], corners[1:])])
    xs = np.linspace(-8.0, 8.0, 17)
    V = np.array([[x, y, z] for x in xs for y, z in yz])
    n = len(yz)
    i = (np.arange(n - 1)[None, :] + n * np.arange(len(xs) - 1)[:, None]).ravel()
    F = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    prn, sn = np.array([0.0, 0.0, 20.0]), np.array([0.0, -12.0, 5.0])
    prior = {"sn": sn, "ls": np.array([0.0, -27.0, -0.5])}
    found, depth, why = subnasale(V, F, prn, prior, dataclasses.replace(shape_cfg, sn_chord="tangent"))
    assert found is not None and np.linalg.norm(found - sn) < 0.5 and depth > 2.0, (found, depth, why)
    _, shallow, _ = subnasale(V, F, prn, prior, dataclasses.replace(shape_cfg, sn_chord="front"))
    assert shallow < 0.5 < depth


def test_tip_along_the_fitted_heads_own_frankfurt_frame(shape_cfg):
    """The nose tip's direction is the prior fit's own Frankfurt forward (its tragions and orbitales),
    not the similarity's: a prior fit pitched 10 degrees about its nose tip finds the cap's point along
    its own forward; one whose frame turns beyond frankfurt_max_deg falls back to the generic's."""
    from facefit.generic import load_generic_head
    from facefit.mesh import Mesh
    from facefit.register.shape_evidence import fitted_frankfurt, shape_evidence

    head = load_generic_head()
    lm = head.points("landmarks")
    tip = head.vertices[lm["prn"]]
    t = np.radians(10.0)
    R = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(t), np.sin(t)], [0.0, -np.sin(t), np.cos(t)]])
    base = (head.vertices - tip) @ R.T + tip
    own = fitted_frankfurt(base, head, shape_cfg.frankfurt_max_deg)
    r = 10.0
    centre = tip - r * own[2]
    cloud = Mesh(_cap(centre, r), np.zeros((0, 3), np.int64))
    cfg = dataclasses.replace(shape_cfg, landmarks=["prn"])
    used, _ = shape_evidence(cloud, np.eye(4), base, head, cfg)
    assert np.linalg.norm(used["prn"] - (centre + r * own[2])) < 0.3, used
    generic = head.head_frame()[:3, :3]
    assert np.linalg.norm((centre + r * own[2]) - (centre + r * generic[2])) > 1.5  # the two frames' tips part
    assert np.allclose(fitted_frankfurt(base, head, 5.0), generic)


def test_tip_farther_than_the_subnasales_limit_is_kept(shape_cfg):
    """A nose tip 7 mm from the prior's (the prior puts it where MakeHuman noses keep their tip vertex,
    6.2-6.4 mm from the pronasale on OOD faces) is accepted under prn_max_offset_mm, over max_offset_mm."""
    from facefit.register.shape_evidence import shape_features, tip_direction

    centre, r = np.array([0.0, 0.0, 0.0]), 10.0
    P = _cap(centre, r)
    prior_tip = P[np.argmin(np.linalg.norm(P - (centre + r * tip_direction(41.0)), axis=1))]
    assert shape_cfg.max_offset_mm < np.linalg.norm(prior_tip - (centre + [0.0, 0.0, r])) < shape_cfg.prn_max_offset_mm
    prior = {"prn": prior_tip, "sn": centre + [0.0, -12.0, 2.0], "ls": centre + [0.0, -20.0, 4.0]}
    det = shape_features(P, None, prior, shape_cfg)[0]
    assert det.accepted and np.linalg.norm(det.point - (centre + [0.0, 0.0, r])) < 0.3, det
