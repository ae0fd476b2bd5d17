"""The pose search on scans with rough hair (register/rigid.py: nose-tip candidates only where a point's
normal agrees with its neighbourhood's; samples drawn by projected area, [register.rigid]
projected_sampling, off by default): a noise spike does not outrank a nose, a rough patch takes no
more than its smooth share of projected samples, and the simulated hair-volume scan whose pose the
search used to get wrong (subject 1, seed 0: 57 degrees off) is found."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from facefit.mesh import Mesh


@pytest.fixture(scope="module")
def rc():
    from facefit.config import load_config, section
    from facefit.register.config import RigidConfig

    return section(load_config(), "register.rigid", RigidConfig)


def test_projected_areas_count_a_rough_patch_as_its_smooth_area(flat_grid):
    from facefit.register.rigid import projected_areas, sample_surface, triangle_areas

    V, F = flat_grid(61, 1.0)
    rough = V[:, 0] > 30.0
    V[rough, 2] = np.random.default_rng(0).normal(0.0, 1.0, rough.sum())  # 1 mm range noise, 1 mm spacing
    up = np.tile([0.0, 0.0, 1.0], (len(F), 1))
    flat = V[F][:, :, 0].mean(1) < 30.0
    np.testing.assert_allclose(projected_areas(V, F, up)[flat], triangle_areas(V, F)[flat])
    m = Mesh(V, F)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    share = {}
    for name, area_normal in (("raw", None), ("projected", up)):
        ps = sample_surface(m, 4000, face_normal=fn, area_normal=area_normal)
        share[name] = float((ps.points[:, 0] > 30.0).mean())
    # the crumpled half has about 1.5 times the flat half's area: raw sampling gives it ~60 %
    assert share["raw"] > 0.57
    assert abs(share["projected"] - 0.5) < 0.03


def test_a_noise_spike_does_not_outrank_the_nose():
    """On a sphere with a 5 mm 'nose' bump, a crown whose samples' normals are tilted at random by
    about 50 degrees (rough hair sampled at a few mm) holds the most prominent points by its normals'
    noise alone; with the agreement test the nose is among the first candidates."""
    from scipy.spatial import cKDTree

    from facefit.register.rigid import PointSet, nose_tip_hypotheses, point_prominence

    rng = np.random.default_rng(1)
    d = rng.normal(size=(6000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    arc = 90.0 * np.arccos(np.clip(d[:, 2], -1, 1))
    P = d * (90.0 + 5.0 * np.exp(-((arc / 12.0) ** 2)))[:, None]
    N = d.copy()
    hair = d[:, 1] > 0.6
    N[hair] += 1.2 * rng.normal(size=(hair.sum(), 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    _, nbr = cKDTree(P).query(P, 40)
    nose = np.linalg.norm(P - [0.0, 0.0, 95.0], axis=1) < 10.0
    prom = point_prominence(P, N, nbr)
    assert prom[hair].max() > prom[nose].max()  # the noise alone outranks the nose
    tip, up = np.zeros(3), np.array([0.0, 0.0, 1.0])
    # the template's tip (the origin) goes onto each candidate: ts[:k] are the k candidates
    _, ts = nose_tip_hypotheses(PointSet(P, N), nbr, tip, up, 3, 1, 25.0, 180.0)
    assert ts[0] @ [0.0, 1.0, 0.0] > 0.6 * 85.0  # every point a candidate: the first lies in the hair
    _, ts = nose_tip_hypotheses(PointSet(P, N), nbr, tip, up, 3, 1, 25.0, 45.0)
    assert (np.linalg.norm(ts[:3] - [0.0, 0.0, 95.0], axis=1) < 10.0).any()


@pytest.fixture(scope="module")
def hair_db(facefit_home, tmp_path_factory):
    """Subject 1 of seed 0 with hair volume (16 mm, blond), full resolution: make-db with
    [synth] hair_volume_share = 1 (the scan of bench_binding --hair-volume s0001)."""
    import os

    from facefit.synth.make_db import make_db

    root = tmp_path_factory.mktemp("hair_pose")
    toml = root / "hair.toml"
    toml.write_text("[synth]\nhair_volume_share = 1.0\n")
    old = os.environ.get("FACEFIT_CONFIG")
    os.environ["FACEFIT_CONFIG"] = str(toml)
    try:
        make_db(root / "db", 1, 0, 1, "full", first=1)
    finally:
        if old is None:
            del os.environ["FACEFIT_CONFIG"]
        else:
            os.environ["FACEFIT_CONFIG"] = old
    return root / "db"


def test_hair_volume_scan_gets_the_right_pose(hair_db, rc):
    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.io import read_mesh, read_scan
    from facefit.mesh import procrustes
    from facefit.register.config import fit_config
    from facefit.register.fit import prepare_scan, search_pose
    from facefit.register.rigid import inner_face_vertices

    head = load_generic_head()
    fc = fit_config(load_config())
    scan, _ = read_scan(hair_db / "scans" / "s0001" / "scan.obj", units="mm")
    truth = read_mesh(hair_db / "truth" / "s0001" / "head.ply").vertices
    idx = np.flatnonzero(inner_face_vertices(head))
    T_true = procrustes(head.vertices[idx], truth[idx], scale=True)
    cleaned, surface = prepare_scan(scan, fc)

    def error_deg(cfg) -> float:
        S = search_pose(cleaned.mesh, surface, head, cleaned.large_faces, cfg, fc.surface).similarity
        R = S[:3, :3] / np.cbrt(np.linalg.det(S[:3, :3])) @ np.eye(3)
        Rt = T_true[:3, :3] / np.cbrt(np.linalg.det(T_true[:3, :3]))
        return float(np.degrees(np.arccos(np.clip((np.trace(R.T @ Rt) - 1) / 2, -1, 1))))

    assert error_deg(fc.rigid) < 8.0
    # the search as it was (every point a candidate) takes a pose 57 degrees off here
    assert error_deg(dataclasses.replace(fc.rigid, prominence_agree_deg=180.0)) > 20.0
