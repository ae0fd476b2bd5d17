"""Automatic rigid normalisation (facefit.register.rigid.rigid_align): make-db scans (cap, neck and
shoulders, holes, random pose) in extra forced poses (upside down, profile, rolled), a face-only
frontal cut, all within a few degrees of the truth similarity; non-faces are rejected.

The truth similarity is the Procrustes fit (with scale) of the generic head's inner-face vertices
onto the subject's, which make-db writes in the scan's frame (DB/truth/<id>/head.ply)."""
from __future__ import annotations

import numpy as np
import pytest

from facefit.errors import FacefitError
from facefit.mesh import Mesh, apply_transform, face_normals, procrustes, submesh


@pytest.fixture(scope="module")
def head():
    from facefit.generic import load_generic_head

    return load_generic_head()


@pytest.fixture(scope="module")
def rc():
    from facefit.config import load_config, section
    from facefit.register.config import RigidConfig

    return section(load_config(), "register.rigid", RigidConfig)


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    Ra = A[:3, :3] / np.cbrt(np.linalg.det(A[:3, :3]))
    Rb = B[:3, :3] / np.cbrt(np.linalg.det(B[:3, :3]))
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def rotation(axis, deg: float) -> np.ndarray:
    from facefit.mesh import rotation_from_vector

    a = np.asarray(axis, float)
    return rotation_from_vector(a / np.linalg.norm(a) * np.radians(deg))


@pytest.fixture(scope="module")
def cases(small_db, head):
    """[(scan Mesh, truth similarity 4x4)] for the small database's scans, cleaned as `fit` does."""
    from facefit.cleanup import clean_scan
    from facefit.io import read_mesh, read_scan

    idx = np.unique(np.concatenate([head.region(r) for r in ("eyes", "nose", "mouth", "chin")]))
    out = []
    for d in sorted((small_db / "scans").iterdir()):
        scan, _ = read_scan(d / "scan.obj", units="mm")
        scan, _ = clean_scan(scan)
        truth = read_mesh(small_db / "truth" / d.name / "head.ply").vertices
        out.append((scan, procrustes(head.vertices[idx], truth[idx], scale=True)))
    return out


def forced_pose(scan: Mesh, T_true: np.ndarray, kind: str) -> tuple[Mesh, np.ndarray]:
    """The scan and its truth turned by an extra rotation about the face's own axes, about the scan's centroid."""
    R = T_true[:3, :3] / np.cbrt(np.linalg.det(T_true[:3, :3]))
    fwd, up = R @ [0.0, 0.0, 1.0], R @ [0.0, 1.0, 0.0]
    E = {"upside_down": rotation(fwd, 180.0), "profile": rotation(up, 90.0), "roll90": rotation(fwd, 90.0),
         "nodded": rotation(np.cross(up, fwd), 70.0)}[kind]
    c = scan.vertices.mean(0)
    M = np.eye(4)
    M[:3, :3] = E
    M[:3, 3] = c - E @ c
    return scan.copy(vertices=apply_transform(M, scan.vertices)), M @ T_true


def frontal_cut(scan: Mesh, T_true: np.ndarray) -> Mesh:
    """Only the triangles facing the face's forward direction (a structured-light frontal scan)."""
    R = T_true[:3, :3] / np.cbrt(np.linalg.det(T_true[:3, :3]))
    n = face_normals(scan.vertices, scan.faces)
    if ((scan.vertices[scan.faces].mean(1) - scan.vertices.mean(0)) * n).sum() < 0:
        n = -n
    return submesh(scan, n @ (R @ [0.0, 0.0, 1.0]) > 0.3)[0]


@pytest.mark.parametrize("kind", ["upside_down", "profile", "roll90", "nodded"])
def test_forced_poses_align_to_truth(cases, head, rc, kind):
    from facefit.register.rigid import decompose_similarity, rigid_align

    for scan, T_true in cases:
        s2, T2 = forced_pose(scan, T_true, kind)
        pose = rigid_align(s2, head, rc)
        S, rep = pose.similarity, pose.report()
        err = rotation_error_deg(S, T2)
        assert err < 6.0, (kind, err, rep)
        assert abs(decompose_similarity(S)[0] / decompose_similarity(T2)[0] - 1) < 0.12, rep
        # where the two similarities put the nose tip
        tip = head.vertices[head.points("landmarks")["prn"]][None]
        assert np.linalg.norm(apply_transform(S, tip) - apply_transform(T2, tip)) < 8.0, rep


def test_frontal_face_only_scan(cases, head, rc):
    from facefit.register.rigid import rigid_align

    for scan, T_true in cases[:2]:
        cut = frontal_cut(scan, T_true)
        assert cut.n_vertices < 0.8 * scan.n_vertices  # the cut really removed the sides, neck and back
        pose = rigid_align(cut, head, rc)
        S, rep = pose.similarity, pose.report()
        assert rotation_error_deg(S, T_true) < 6.0, rep


def test_face_mask_scan(cases, head, rc):
    """A face mask (the triangles within 90 mm of the nose tip: no ears, crown or neck, as
    tools/bench_rigid.py's mask variant) aligns too."""
    from facefit.register.rigid import rigid_align

    for scan, T_true in cases[:2]:
        prn = apply_transform(T_true, head.vertices[[head.points("landmarks")["prn"]]])[0]
        near = np.linalg.norm(scan.vertices - prn, axis=1) <= 90.0
        cut = submesh(scan, near[scan.faces].all(1))[0]
        assert cut.n_vertices < 0.5 * scan.n_vertices
        pose = rigid_align(cut, head, rc)
        S, rep = pose.similarity, pose.report()
        assert rotation_error_deg(S, T_true) < 6.0, rep


def test_point_cloud_scan(cases, head, rc):
    from facefit.register.rigid import rigid_align

    scan, T_true = cases[0]
    s2, T2 = forced_pose(scan, T_true, "upside_down")
    pose = rigid_align(Mesh(s2.vertices), head, rc)
    S, rep = pose.similarity, pose.report()
    assert rotation_error_deg(S, T2) < 6.0, rep


def _o3d_mesh(geom, scale: float) -> Mesh:
    v = np.asarray(geom.vertices) * scale
    return Mesh(v, np.asarray(geom.triangles))


@pytest.mark.parametrize("shape", ["sphere", "box", "plane_points"])
def test_non_faces_are_rejected(head, rc, shape):
    import open3d as o3d

    from facefit.register.rigid import rigid_align

    rng = np.random.default_rng(3)
    if shape == "sphere":
        m = _o3d_mesh(o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=60), 95.0)
    elif shape == "box":
        box = o3d.geometry.TriangleMesh.create_box(200.0, 250.0, 180.0).subdivide_midpoint(4)
        m = _o3d_mesh(box, 1.0)
    else:
        p = rng.uniform([-120, -150, 0], [120, 150, 0], size=(20000, 3))
        p[:, 2] = rng.normal(0, 0.2, len(p))
        m = Mesh(p)
    with pytest.raises(FacefitError, match="does not look like a face"):
        rigid_align(m, head, rc)


def test_wrong_units_are_rejected(cases, head):
    """A scan in metres given to fit_scan as millimetres is refused by the one head-size check
    (io.units.check_extent_matches), which names the unit that fits."""
    from facefit.register.fit import fit_scan

    scan, _ = cases[0]
    with pytest.raises(FacefitError, match="pass --units m"):
        fit_scan(scan.copy(vertices=scan.vertices / 1000.0), head=head)


def test_batch_icp_recovers_a_small_offset(head, rc):
    """The batched ICP moves each of several perturbed poses of the face template back onto itself."""
    from facefit.mesh import rotation_from_vector
    from facefit.register.rigid import batch_icp_rigid, rigid_templates

    T = rigid_templates(head, rc)
    rng = np.random.default_rng(0)
    W = rng.normal(size=(5, 3))
    W *= np.radians(8.0) / np.linalg.norm(W, axis=1, keepdims=True)
    Rs = rotation_from_vector(W)
    c = T.face.points.mean(0)  # turned about the face (the MakeHuman origin is at the feet)
    ts = c - Rs @ c + rng.normal(0, 4.0, size=(5, 3))
    R2, t2 = batch_icp_rigid(T.coarse, T.face, Rs, ts, 12, 20.0, rc)
    for R, t in zip(R2, t2):
        assert np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) < 1.0
        assert np.linalg.norm(R @ c + t - c) < 1.5


def side_cut(scan: Mesh, T_true: np.ndarray, deg: float) -> Mesh:
    """What a camera `deg` degrees to one side of the face (about its up axis) sees, as
    tools/bench_rigid.py's half variant."""
    from facefit.synth.scanner import visible_part

    R = T_true[:3, :3] / np.cbrt(np.linalg.det(T_true[:3, :3]))
    return visible_part(scan, rotation(R @ [0.0, 1.0, 0.0], deg) @ (R @ [0.0, 0.0, 1.0]), 0.1)


def test_half_face_scans_align(cases, head, rc):
    """One-sided scans (a camera 60-70 degrees to either side) align within the benchmark's failure
    bound; measured 1.9-7.2 degrees on these 12 cuts (the code before the one-sided handling: 159 and
    10.8 degrees on two of them)."""
    from facefit.register.rigid import rigid_align

    for scan, T_true in cases:
        for deg in (-70.0, -60.0, 60.0, 70.0):
            cut = side_cut(scan, T_true, deg)
            assert cut.n_vertices < 0.6 * scan.n_vertices  # the far side of the face is gone
            pose = rigid_align(cut, head, rc)
            S, rep = pose.similarity, pose.report()
            assert rotation_error_deg(S, T_true) < 10.0, (deg, rotation_error_deg(S, T_true), rep)
            assert rep["one_sided"], rep
    pose = rigid_align(cases[0][0], head, rc)
    S, rep = pose.similarity, pose.report()
    assert not rep["one_sided"], rep  # a whole head scan


def test_nearest_grid_lookup(rc):
    """The grid's point for a query is at most a cell diagonal farther than the true nearest one, and
    there is none beyond reach."""
    from facefit.register.rigid import PointSet, nearest_grid

    rng = np.random.default_rng(1)
    p = rng.normal(size=(2000, 3))
    p = 100.0 * p / np.linalg.norm(p, axis=1, keepdims=True)  # a sphere's surface, radius 100 mm
    ps = PointSet(p, p / 100.0)
    cell, reach = float(rc.grid_mm), 20.0
    g = nearest_grid(ps, cell, reach)
    q = rng.uniform(-150.0, 150.0, size=(20000, 3))
    d_true, _ = ps.tree.query(q)
    j = g.lookup(q)
    found = j >= 0
    d = np.linalg.norm(q[found] - p[j[found]], axis=1)
    assert (d <= d_true[found] + np.sqrt(3) * cell + 1e-9).all()
    assert found[d_true < reach - np.sqrt(3) * cell].all()  # well within reach: always an answer
    assert not found[d_true > reach + 2 * np.sqrt(3) * cell].any()  # far outside: none


def test_one_rotation_conversion():
    """mesh.rotation_from_vector: a vector and a batch give the same rotations, proper and orthonormal,
    turning by |w| about w (the axis stays put); the zero vector is the identity."""
    from facefit.mesh import rotation_from_vector

    W = np.random.default_rng(2).normal(size=(6, 3))
    Rs = rotation_from_vector(W)
    for w, R in zip(W, Rs):
        np.testing.assert_allclose(rotation_from_vector(w), R, atol=1e-14)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1.0)
        np.testing.assert_allclose(R @ w, w, atol=1e-12)
        assert np.isclose(np.degrees(np.arccos((np.trace(R) - 1) / 2)), np.degrees(np.linalg.norm(w) % (2 * np.pi))
                          if np.linalg.norm(w) <= np.pi else 360 - np.degrees(np.linalg.norm(w)))
    np.testing.assert_array_equal(rotation_from_vector(np.zeros(3)), np.eye(3))


def test_fpfh_search_gives_the_same_pose_after_other_random_draws(head, rc):
    """Open3D's RANSAC draws from one process-wide generator: without seeding, the second fit of a scan
    in a process took another pose (an OOD scan moved 6 mm)."""
    import open3d as o3d

    from facefit.register.rigid import PointSet, _fpfh_hypothesis, sample_surface

    tmpl = sample_surface(Mesh(head.vertices, head.faces), 3000, seed=4)
    R = rotation([0.3, 1.0, 0.2], 40.0)
    scan = sample_surface(Mesh(head.vertices @ R.T + [5.0, -3.0, 20.0], head.faces), 4000, seed=5)
    tmpl, scan = PointSet(tmpl.points, tmpl.normals), PointSet(scan.points, scan.normals)
    first = _fpfh_hypothesis(tmpl, scan, rc, 1.0)
    o3d.utility.random.seed(12345)  # another user of the generator in between
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points))
    pc.segment_plane(1.0, 3, 50)
    second = _fpfh_hypothesis(tmpl, scan, rc, 1.0)
    assert first is not None and second is not None
    np.testing.assert_array_equal(first, second)
