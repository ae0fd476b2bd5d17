"""Structured-light scans (make-db --scanner structured-light): a frontal camera with a projector beside it.
What the scanner sees, the orientation of open scans whose centroid lies in front of their surface
(a bust: face and shoulders), and the shape-prior fit on such a partial face.

Fixtures: two low-resolution structured-light scans (seed 21). At this seed both break the old
orientation rule (normals away from the centroid), so the tests below fail with it.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from facefit.mesh import apply_transform, face_normals, vertex_normals


@pytest.fixture(scope="module")
def sl_db(facefit_home, tmp_path_factory):
    from facefit.synth.make_db import make_db

    out = tmp_path_factory.mktemp("sl") / "db"
    report = make_db(out, n=2, seed=21, workers=1, resolution="low", scanner="structured-light")
    assert all("error" not in r for r in report), report
    return out


def _scan(db, sid):
    from facefit.io import read_scan

    return read_scan(db / "scans" / sid / "scan.obj", units="mm")[0]


def _truth(db, sid):
    from facefit.io import read_mesh

    head = read_mesh(db / "truth" / sid / "head.ply").vertices
    T = np.array(json.loads((db / "truth" / sid / "pose.json").read_text())["scan_from_subject"])
    return head, T


def test_scanner_sees_the_front_only(sl_db):
    import open3d as o3d

    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.pipeline.catalog import Catalog

    cfg = load_config()["scanner"]["structured_light"]
    head = load_generic_head()
    lm = head.points("landmarks")
    for sid in ("s0000", "s0001"):
        scan = _scan(sl_db, sid)
        truth, T = _truth(sl_db, sid)
        assert scan.texture.shape == (cfg["rows_low"], cfg["columns_low"] * len(cfg["views_yaw_deg"]), 3)
        assert scan.uv.min() >= 0.0 and scan.uv.max() <= 1.0
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(scan.vertices.astype(np.float32), scan.faces.astype(np.uint32))
        d = scene.compute_distance(o3d.core.Tensor(truth.astype(np.float32))).numpy()
        # the face is there, the back of the head is not (the subject faces +z in its own frame)
        subj = apply_transform(np.linalg.inv(T), truth)
        assert d[lm["prn"]] < 2.0 and d[lm["n"]] < 2.0
        seen = apply_transform(np.linalg.inv(T), scan.vertices)
        back = (seen[:, 2] < subj[:, 2].min() + 40.0) & (seen[:, 1] > subj[lm["en_l"], 1])  # the skull's back
        assert back.mean() < 0.005
        # the range grid is not wrapped: no triangle joins the image's first and last columns
        assert np.ptp(scan.uv[scan.faces][..., 0], axis=1).max() < 0.1
    meta = {s["scan_id"]: s for s in Catalog(sl_db).scans()}
    assert "structured-light" in json.dumps(meta["s0000"])


def test_unknown_scanner_is_refused(tmp_path, facefit_home):
    from facefit.errors import FacefitError
    from facefit.synth.make_db import make_db

    with pytest.raises(FacefitError, match="scanner 'laser' is unknown"):
        make_db(tmp_path / "x", n=1, resolution="low", scanner="laser")
    assert not (tmp_path / "x" / "scans").exists()


def test_winding_outward_on_a_bust(sl_db):
    from facefit.mesh import winding_points_outward

    for sid in ("s0000", "s0001"):
        scan = _scan(sl_db, sid)
        # the scanner winds its triangles towards the camera (outward)
        truth, T = _truth(sl_db, sid)
        fn = face_normals(scan.vertices, scan.faces)
        cam = T[:3, :3] @ np.array([0.0, 0.0, 1.0])  # the subject's forward axis, roughly the camera's
        assert (fn @ cam > 0).mean() > 0.7
        assert winding_points_outward(scan.vertices, scan.faces)
        assert not winding_points_outward(scan.vertices, scan.faces[:, ::-1])


def test_cloud_normals_oriented_outward(sl_db):
    from facefit.mesh import orient_normals_outward

    scan = _scan(sl_db, "s0000")
    vn = vertex_normals(scan.vertices, scan.faces)
    flipped = np.where((np.random.default_rng(0).random(len(vn)) < 0.5)[:, None], -vn, vn)
    out = orient_normals_outward(scan.vertices, flipped)
    assert ((out * vn).sum(1) > 0).mean() > 0.95


def test_scan_to_model_rows_keep_a_partial_face_in_place(sl_db):
    """From the true pose, the prior fit of a frontal scan with and without the scan -> model rows: without
    them the model slides and shrinks over the partial face (a smaller face further forward fits as well)."""
    from dataclasses import replace

    from facefit.cleanup import clean_scan
    from facefit.config import load_config, section
    from facefit.generic import load_generic_head
    from facefit.mesh import procrustes
    from facefit.register.local import ScanSurface
    from facefit.register.rigid import sample_surface
    from facefit.register.shape_prior import fit_shape_prior, load_shape_prior

    cfg = load_config()
    rc = section(cfg, "register.prior")
    bind_deg = section(cfg, "register.surface").bind_normal_deg
    head = load_generic_head()
    lm = np.array(list(head.points("landmarks").values()))
    prior = load_shape_prior(head, rc)
    scan, _ = clean_scan(_scan(sl_db, "s0001"), section(cfg, "cleanup"))
    surface = ScanSurface.build(scan)
    truth, _ = _truth(sl_db, "s0001")
    S = procrustes(head.vertices, truth, scale=True)
    points = sample_surface(scan, rc.symmetric_points, seed=3, outward=surface.outward)
    errors = {}
    for label, weights in (("with", rc.symmetric_weights), ("without", (0.0,) * len(rc.lambdas))):
        V = fit_shape_prior(prior, head.faces, S, surface, replace(rc, symmetric_weights=weights), bind_deg,
                            scan_points=points).vertices
        errors[label] = float(np.linalg.norm(V[lm] - truth[lm], axis=1).mean())
    assert errors["with"] < 3.5, errors
    # measured 1.86 with, 2.83 without (the first round's 10 mm correspondence cap also holds the face
    # somewhat; with 20 mm the gap was over 1 mm)
    assert errors["with"] < errors["without"] - 0.5, errors


def test_round_lists_must_match(tmp_path):
    """Per-round lists of unequal length are refused when the configuration is read."""
    from facefit.config import load_config
    from facefit.errors import FacefitError

    user = tmp_path / "rounds.toml"
    user.write_text("[register.prior]\nsymmetric_weights = [1.0]\n")
    with pytest.raises(FacefitError, match="one value per round"):
        load_config(user)



@pytest.mark.parametrize("cloud", [False, True])
def test_rim_points_do_not_bind(cloud):
    """A flat square scan (a mesh, or its points): a point above its inside binds, one beside its rim,
    at the same height, does not, and neither does one over a hole in it."""
    from facefit.mesh import Mesh
    from facefit.register.local import ScanSurface

    g = np.stack(np.meshgrid(np.arange(41.0), np.arange(41.0)), -1).reshape(-1, 2)
    hole = np.linalg.norm(g - [10.0, 10.0], axis=1) < 4.0
    idx = np.arange(41 * 41).reshape(41, 41)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    faces = faces[~hole[faces].any(1)]
    keep = np.unique(faces)
    remap = np.full(len(g), -1)
    remap[keep] = np.arange(len(keep))
    verts = np.c_[g[keep], np.random.default_rng(0).normal(0, 0.02, len(keep))]  # scanner noise
    mesh = Mesh(verts, remap[faces]) if not cloud else Mesh(verts, np.zeros((0, 3), np.int64))
    surface = ScanSurface.build(mesh)  # the configuration's rim_spacings (1.5)
    q = np.array([[20.3, 20.6, 3.0], [0.4, 39.6, 3.0], [46.0, 20.0, 3.0], [-5.0, 30.0, 1.0], [10.0, 10.0, 1.0]])
    border = surface.closest(q)["border"]
    np.testing.assert_array_equal(border, [False, False, True, True, True])


def test_fit_command_on_a_structured_light_scan(sl_db, tmp_path):
    """`facefit fit` without landmarks on a coarse frontal scan with shoulders: the inner face lands on
    the subject's (the fourth round's code put it 184 mm off: the scan came out inside-out)."""
    from facefit.cli import main
    from facefit.generic import load_generic_head

    out = tmp_path / "fit"
    assert main(["fit", str(sl_db / "scans" / "s0001" / "scan.obj"), "--out", str(out)]) == 0
    got = json.loads((out / "landmarks.json").read_text())
    truth = json.loads((sl_db / "truth" / "s0001" / "landmarks.json").read_text())["landmarks"]
    assert got["units"] == "mm" and set(load_generic_head().points("landmarks")) <= set(got["landmarks"])
    inner = ["prn", "sn", "ls", "li", "sto", "n", "en_l", "en_r", "ex_l", "ex_r", "ch_l", "ch_r", "al_l", "al_r"]
    err = [np.linalg.norm(np.array(got["landmarks"][n]) - truth[n]) for n in inner]
    assert np.mean(err) < 4.0, dict(zip(inner, np.round(err, 1)))
    report = json.loads((out / "report.json").read_text())
    assert 0.0 < report["confidence"]["value"] <= 1.0
    # what the frontal camera saw is observed; the cap's vertex is the model's prediction
    assert set(report["landmarks_observed"]) | set(report["landmarks_predicted"]) == set(got["landmarks"])
    # sn is not asked for: this coarse frontal scan misses the nose's underside (shape_evidence refuses its sn
    # for that), and sn's vertex meets the hole's rim at 56-62 degrees, about the 60 of bind_normal_deg, so
    # observed or predicted turns on a tenth of a millimetre of the fit (refusing the scan's wrong lip
    # detections took the crisp 10 from 1.52 to 1.08 mm and sn's angle from 56 to 62 degrees)
    assert {"prn", "ls", "li", "n"} <= set(report["landmarks_observed"])
    assert "v" in report["landmarks_predicted"]


def test_smoothed_normals_see_through_noise():
    """A dense noisy plane (0.3 mm samples, 0.2 mm noise, as a dense structured-light scan): its
    triangles' own normals scatter by tens of degrees, the normals averaged over 1.5 mm do not; on a
    sphere of 80 mm they stay radial."""
    from facefit.mesh import smoothed_face_normals

    rng = np.random.default_rng(2)
    n = 120
    g = np.stack(np.meshgrid(np.arange(n) * 0.3, np.arange(n) * 0.3), -1).reshape(-1, 2)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    verts = np.c_[g, rng.normal(0, 0.2, len(g))]
    up = np.array([0.0, 0.0, 1.0])
    raw = np.degrees(np.arccos(np.clip(np.abs(face_normals(verts, faces) @ up), 0, 1)))
    smooth = np.degrees(np.arccos(np.clip(np.abs(smoothed_face_normals(verts, faces, 1.5) @ up), 0, 1)))
    assert np.median(raw) > 30.0 and np.median(smooth) < 8.0
    import open3d as o3d

    sph = o3d.geometry.TriangleMesh.create_sphere(80.0, 200)
    v, f = np.asarray(sph.vertices), np.asarray(sph.triangles)
    nrm = smoothed_face_normals(v, f, 1.5)
    radial = v[f].mean(1) / np.linalg.norm(v[f].mean(1), axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip((nrm * radial).sum(1), -1, 1))).max() < 2.0
