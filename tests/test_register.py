"""Registration (paper section 4): rigid alignment of any pose, automatic feature points, RBF warp,
local deformation with unbound hole vertices, the `facefit fit` command and its bad-input errors.

Fixtures are generated with the toolkit: a MakeHuman subject (base mesh + a few targets) in the
generic topology, ray-cast from a cylinder around it (a Cyberware-like range grid with per-vertex
cylindrical uv), with a hole cut into one cheek, in a random pose.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from facefit.mesh import Mesh, apply_transform


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def make_subject(seed: int, n_targets: int = 8) -> np.ndarray:
    """(n_head, 3) mm: a MakeHuman subject (base + random face targets) in the generic topology."""
    from facefit import makehuman as mh
    from facefit.generic import load_generic_head

    rng = np.random.default_rng(seed)
    base = mh.load_base_mesh()["vertices"].copy()
    pool = [t for f in ("nose", "chin", "mouth", "head", "cheek", "forehead", "eyebrows") for t in mh.list_targets(f)
            if "angle" not in t]  # head-angle targets tilt the head: the truth pose would be off
    for name in rng.choice(pool, n_targets, replace=False):
        idx, delta = mh.load_target(str(name))
        base[idx] += rng.uniform(0.3, 1.0) * delta
    return load_generic_head().from_base(base)


def cylinder_scan(vertices: np.ndarray, faces: np.ndarray, n_theta: int = 160, n_height: int = 180,
                  hole: bool = True, max_edge: float = 6.0) -> Mesh:
    """Ray-cast a mesh from a cylinder (axis y through its centre): a triangulated range grid with uv."""
    import open3d as o3d

    c = vertices.mean(0)
    y0, y1 = vertices[:, 1].min() + 5.0, vertices[:, 1].max() - 2.0
    th = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    ys = np.linspace(y0, y1, n_height)
    T, Y = np.meshgrid(th, ys)
    d = np.stack([-np.sin(T), np.zeros_like(T), -np.cos(T)], -1)
    o = np.stack([c[0] + 400 * np.sin(T), Y, c[2] + 400 * np.cos(T)], -1)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(vertices.astype(np.float32), faces.astype(np.uint32))
    t = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], -1).reshape(-1, 6).astype(np.float32)))["t_hit"]
    t = t.numpy().reshape(T.shape)
    ok = np.isfinite(t)
    P = o + d * np.where(ok, t, 0.0)[..., None]
    if hole:  # a hole in the subject's left cheek (x > 0, forward, mid height)
        cheek = (P[..., 0] > 35) & (P[..., 0] < 60) & (P[..., 2] > c[2]) & (np.abs(P[..., 1] - (c[1] + 10)) < 12)
        ok &= ~cheek
    idx = np.full(T.shape, -1)
    idx[ok] = np.arange(ok.sum())
    a, b = idx, np.roll(idx, -1, axis=1)  # theta wraps around
    a2, b2 = np.roll(a, -1, axis=0), np.roll(b, -1, axis=0)
    quads = np.stack([a[:-1], a2[:-1], b2[:-1], b[:-1]], -1).reshape(-1, 4)
    tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    tri = tri[(tri >= 0).all(1)]
    V = P[ok]
    e = np.linalg.norm(V[tri] - V[np.roll(tri, 1, axis=1)], axis=2).max(1)
    tri = tri[e < max_edge]  # no triangles across depth jumps
    uv = np.stack([T[ok] / (2 * np.pi), (Y[ok] - y0) / (y1 - y0)], 1)
    return Mesh(V, tri, uv=uv)


def make_case(seed: int, **scan_args):
    """(scan in a random pose, truth head vertices in the scan frame, scan_from_subject 4x4)."""
    from facefit.generic import load_generic_head

    rng = np.random.default_rng(seed)
    head = load_generic_head()
    truth = make_subject(seed)
    scan = cylinder_scan(truth, head.faces, **scan_args)
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = rng.uniform(-300, 300, 3)
    return scan.transformed(T), apply_transform(T, truth), T


# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def case():
    return make_case(3)


@pytest.fixture(scope="module")
def head():
    from facefit.generic import load_generic_head

    return load_generic_head()


def _covered(scan, truth):
    from facefit.register.local import ScanSurface

    return ScanSurface.build(scan).closest(truth)["distance"] < 2.0


def _landmark_errors(result, truth, head):
    return np.array([np.linalg.norm(result.landmarks[n] - truth[i]) for n, i in head.points("landmarks").items()])


def test_rigid_alignment_any_pose(head):
    from facefit.config import load_config, section
    from facefit.register.rigid import decompose_similarity, rigid_align

    rc = section(load_config(), "register.rigid")
    for seed in (11, 12):
        scan, truth, T = make_case(seed, n_theta=120, n_height=130)
        pose = rigid_align(scan, head, rc)
        S, rep = pose.similarity, pose.report()
        s, R, _ = decompose_similarity(S)
        angle = np.degrees(np.arccos(np.clip((np.trace(R.T @ T[:3, :3]) - 1) / 2, -1, 1)))
        assert angle < 6.0, (seed, angle, rep)
        assert 0.85 < s < 1.2


def test_fit_with_true_landmarks(case, head):
    from facefit.register.fit import fit_scan

    scan, truth, _ = case
    lms = {n: truth[i] for n, i in head.points("landmarks").items()}
    r = fit_scan(scan, lms)
    err = np.linalg.norm(r.vertices - truth, axis=1)
    cov = _covered(scan, truth)
    # measured 0.63 mm for this case (see docs/registration.md); bound with margin
    assert err[cov].mean() < 1.0
    assert r.report["foldovers"] == 0
    assert r.report["generic_head"] == head.fingerprint()  # what build-model checks
    # every landmark was given: the fit passes through them (pinned), measured 0.000 mm
    assert _landmark_errors(r, truth, head).mean() < 0.05
    assert r.bound.sum() > 1000 and np.isnan(r.uv[~r.bound]).all() and np.isfinite(r.uv[r.bound]).all()


def test_automatic_fit_and_holes(case, head):
    from facefit.register.fit import fit_scan

    scan, truth, T = case
    r = fit_scan(scan)
    cov = _covered(scan, truth)
    err = np.linalg.norm(r.vertices - truth, axis=1)
    assert err[cov].mean() < 1.3  # measured 0.83 mm for this case
    assert _landmark_errors(r, truth, head).mean() < 1.0  # measured 0.58 mm
    assert r.report["foldovers"] == 0
    # the cheek hole (subject's left, forward, mid height): truth vertices there are not scanned,
    # and the fit must leave them unbound and smooth (no spike into the hole)
    Tinv = np.linalg.inv(T)
    tv = apply_transform(Tinv, truth)
    c = tv.mean(0)
    in_hole = (tv[:, 0] > 40) & (tv[:, 0] < 55) & (tv[:, 2] > c[2] + 20) & (np.abs(tv[:, 1] - (c[1] + 10)) < 6) & ~cov
    assert in_hole.sum() >= 3
    assert not r.bound[in_hole].any()
    assert err[in_hole].max() < 8.0
    # the rigid normalisation for PCA is rotation + translation only (sizes kept)
    ext = np.ptp(r.head_frame_vertices, axis=0)
    assert np.allclose(ext, np.ptp(apply_transform(Tinv, r.vertices), axis=0), rtol=0.05)


def test_paper_method_moves_every_vertex(case):
    from facefit.register.fit import fit_scan
    from facefit.register.local import ScanSurface

    scan, truth, _ = case
    r = fit_scan(scan, method="paper")
    assert r.bound.all()
    d = ScanSurface.build(scan).closest(r.vertices)["distance"]
    assert np.quantile(d, 0.99) < 0.05  # every vertex lies on the scan


def test_cli_writes_four_files(tmp_path, case, head):
    from facefit.cli import main
    from facefit.io import write_mesh
    from facefit.register.fit import FitResult

    scan, truth, _ = case
    # the scan in centimetres, units given: outputs come back in cm
    write_mesh(tmp_path / "scan.obj", scan, units="cm")
    lm = {n: (truth[i] / 10).tolist() for n, i in list(head.points("landmarks").items())[:12]}
    (tmp_path / "lm.json").write_text(json.dumps({"units": "cm", "landmarks": lm}))
    rc = main(["fit", str(tmp_path / "scan.obj"), "--out", str(tmp_path / "fit"), "--units", "cm",
               "--landmarks", str(tmp_path / "lm.json")])
    assert rc == 0
    out = tmp_path / "fit"
    assert {p.name for p in out.iterdir()} >= {"fit.ply", "landmarks.json", "report.json", "fit.npz"}
    lms = json.loads((out / "landmarks.json").read_text())
    assert lms["units"] == "cm" and set(lms["landmarks"]) == set(head.points("landmarks"))
    rep = json.loads((out / "report.json").read_text())
    assert {"seconds", "residual_mm", "bound", "confidence", "foldovers"} <= set(rep)
    back = FitResult.load(out)  # back in mm
    cov = _covered(scan, truth)
    assert np.linalg.norm(back.vertices - truth, axis=1)[cov].mean() < 2.5
    z = np.load(out / "fit.npz")
    assert {"vertices", "uv", "bound", "distance", "scan_from_head", "head_frame_vertices"} <= set(z.files)


def test_bad_inputs_exit_2(tmp_path, case, head, capsys):
    from facefit.cli import main
    from facefit.io import write_mesh

    scan, truth, _ = case
    write_mesh(tmp_path / "scan.obj", scan)

    def fit(*extra):
        return main(["fit", str(tmp_path / "scan.obj"), "--out", str(tmp_path / "o"), *extra])

    # a scan in metres declared as mm
    write_mesh(tmp_path / "m.ply", scan.copy(vertices=scan.vertices / 1000.0), units="mm")
    assert main(["fit", str(tmp_path / "m.ply"), "--out", str(tmp_path / "o"), "--units", "mm"]) == 2
    # two landmarks at one spot
    lm = {n: truth[i].tolist() for n, i in head.points("landmarks").items()}
    lm["en_r"] = lm["en_l"]
    (tmp_path / "dup.json").write_text(json.dumps({"units": "mm", "landmarks": lm}))
    assert fit("--landmarks", str(tmp_path / "dup.json")) == 2
    # one landmark far off the surface is dropped and reported; most of them far off is an error
    lm = {n: truth[i].tolist() for n, i in head.points("landmarks").items()}
    lm["prn"] = (np.array(lm["prn"]) + 80.0).tolist()
    (tmp_path / "far.json").write_text(json.dumps({"units": "mm", "landmarks": lm}))
    assert fit("--landmarks", str(tmp_path / "far.json")) == 0
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert "prn" in rep["landmarks_dropped_off_surface"] and "prn" not in rep["landmarks_used"]
    (tmp_path / "o" / "fit.ply").unlink()
    shifted = {n: (np.array(p) + 80.0).tolist() for n, p in lm.items()}
    (tmp_path / "far2.json").write_text(json.dumps({"units": "mm", "landmarks": shifted}))
    assert fit("--landmarks", str(tmp_path / "far2.json")) == 2
    # an empty scan, and a non-face scan (a sphere the size of a head)
    (tmp_path / "empty.obj").write_text("# nothing\n")
    assert main(["fit", str(tmp_path / "empty.obj"), "--out", str(tmp_path / "o")]) == 2
    import open3d as o3d

    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=90.0, resolution=60)
    write_mesh(tmp_path / "sphere.ply", Mesh.from_o3d(sphere))
    assert main(["fit", str(tmp_path / "sphere.ply"), "--out", str(tmp_path / "o"), "--units", "mm"]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "Traceback" not in err
    assert not (tmp_path / "o" / "fit.ply").exists()


def test_nan_scan_is_an_error():
    from facefit.errors import FacefitError
    from facefit.register.fit import fit_scan

    v = np.random.default_rng(0).normal(size=(1000, 3)) * 80
    v[5] = np.nan
    with pytest.raises(FacefitError, match="NaN"):
        fit_scan(Mesh(v))


def test_given_points_are_honoured(case, head):
    """The user's points are manual: the fit passes through every given point (the RBF interpolates them,
    Eq. 1-3, and the local deformation pins them), also when they are a little off the truth."""
    from facefit.register.fit import fit_scan

    scan, truth, _ = case
    lm = head.points("landmarks")
    names = ["prn", "en_l", "en_r", "ex_l", "ex_r", "ch_l", "ch_r", "sn", "al_l", "al_r", "pg", "n"]
    rng = np.random.default_rng(1)
    given = {n: truth[lm[n]] + rng.normal(0, 0.3, 3) for n in names}  # a user's click is not exact
    r = fit_scan(scan, given)
    for n in names:
        assert np.linalg.norm(r.vertices[lm[n]] - given[n]) < 1e-6, n
        assert np.linalg.norm(r.landmarks[n] - given[n]) < 1e-6, n
    assert r.bound[[lm[n] for n in names]].all()
    assert r.report["foldovers"] == 0


# --- make-db scans (caps, shoulders, random pose), the shape prior and the initial-similarity hook ---
# measured on the 3-scan low-resolution small_db (inner face 0.48-0.64, mean 0.55 mm; landmarks mean 0.62 mm)
INNER_FACE_BOUND_MM = 0.9
LANDMARK_BOUND_MM = 1.0
def _read_truth(db, sid):
    import open3d as o3d

    truth = np.asarray(o3d.io.read_triangle_mesh(str(db / "truth" / sid / "head.ply")).vertices, np.float64)
    tl = json.loads((db / "truth" / sid / "landmarks.json").read_text())
    return truth, tl


def _face_mask(head):
    m = np.zeros(head.n_vertices, bool)
    m[np.concatenate([head.region(r) for r in ("eyes", "nose", "mouth", "chin")])] = True
    return m


def test_shape_prior_spans_a_makehuman_subject(head):
    from facefit.config import load_config, section
    from facefit.register.shape_prior import load_shape_prior

    prior = load_shape_prior(head, section(load_config(), "register.prior"))
    assert prior.basis.shape[0] == 3 * head.n_vertices and prior.n_components > 100
    truth = make_subject(5)  # base + random face targets, in the generic head's frame
    c = np.linalg.lstsq(prior.basis, (truth - prior.mean).ravel(), rcond=None)[0]
    # the targets are in the span: least squares recovers the subject (far below the generic-head gap)
    assert np.linalg.norm(prior.shape(c) - truth, axis=1).mean() < 0.05
    assert np.linalg.norm(prior.mean - truth, axis=1).mean() > 0.5


def test_make_db_fit_from_true_pose_with_feature_points(small_db, head):
    from facefit.io import read_scan
    from facefit.mesh import procrustes
    from facefit.register.fit import fit_scan

    fm = _face_mask(head)
    errs, lm_errs = [], []
    for sid in sorted(p.name for p in (small_db / "scans").iterdir()):
        scan, _ = read_scan(small_db / "scans" / sid / "scan.obj")
        truth, tl = _read_truth(small_db, sid)
        S = procrustes(head.vertices[fm], truth[fm], scale=True)
        fps = {n: np.array(tl["landmarks"][n]) for n in tl["groups"]["feature_points"]}
        r = fit_scan(scan, fps, initial_similarity=S)
        assert r.report["rigid"]["source"] == "initial" and "shape_prior" in r.report
        assert r.report["foldovers"] == 0
        errs.append(np.linalg.norm(r.vertices - truth, axis=1)[fm].mean())
        lm_errs.append(np.mean([np.linalg.norm(r.landmarks[n] - np.array(tl["landmarks"][n]))
                                for n in tl["groups"]["landmarks"]]))
    # measured on this fixture: see docs/registration.md; bounds with margin
    assert np.mean(errs) < INNER_FACE_BOUND_MM, errs
    assert np.mean(lm_errs) < LANDMARK_BOUND_MM, lm_errs


def test_initial_similarity_is_checked(case):
    from facefit.errors import FacefitError
    from facefit.register.fit import fit_scan

    scan, _, _ = case
    with pytest.raises(FacefitError, match="4x4"):
        fit_scan(scan, initial_similarity=np.eye(3))
    with pytest.raises(FacefitError, match="scales"):
        fit_scan(scan, initial_similarity=np.diag([1e-3, 1e-3, 1e-3, 1.0]))


def test_half_face_scan_is_low_confidence(case, head):
    from facefit.register.fit import fit_scan

    scan, truth, T = case
    # drop the subject's right half (x < 0 in the subject's frame): a documented best effort
    local = apply_transform(np.linalg.inv(T), scan.vertices)
    keep_v = local[:, 0] > local[:, 0].mean() + 5.0
    keep_f = keep_v[scan.faces].all(1)
    from facefit.mesh import submesh

    half, _ = submesh(scan, keep_f)
    from facefit.register.local import ScanSurface

    lms = {n: truth[i] for n, i in head.points("landmarks").items()}
    # landmarks off the scan (the missing half) are an error, a clear one
    from facefit.errors import FacefitError

    with pytest.raises(FacefitError, match="far off the scan surface"):
        fit_scan(half, lms)
    d = ScanSurface.build(half).closest(np.array(list(lms.values())))["distance"]
    r = fit_scan(half, {n: p for (n, p), di in zip(lms.items(), d) if di < 2.0})
    assert r.report["confidence"]["level"] != "high"
    assert any("bound" in s for s in r.report["confidence"]["reasons"])


def test_similarity_step_matches_its_jacobian_and_is_projected_out(head):
    from facefit.register.shape_prior import remove_similarity_directions, similarity_jacobian, similarity_step

    rng = np.random.default_rng(3)
    X = head.vertices[::50]
    mu = X.mean(0)
    d = 1e-4 * rng.normal(size=7)
    moved = apply_transform(similarity_step(d, mu), X)
    lin = X + np.einsum("mjk,k->mj", similarity_jacobian(X, mu), d)
    # first order: the difference is O(|d|^2 |X - mu|), far below the O(|d| |X - mu|) step itself
    assert np.abs(moved - lin).max() < 1e-3 * np.abs(moved - X).max()
    J = similarity_jacobian(head.vertices, head.vertices.mean(0)).reshape(-1, 7)
    Bp = remove_similarity_directions(rng.normal(size=(J.shape[0], 5)), head.vertices)
    assert np.abs(J.T @ Bp).max() < 1e-8 * np.abs(J).max() * np.abs(Bp).max() * J.shape[0]


def test_shape_prior_fit_recovers_a_wrong_scale(head):
    """The rigid stage's uniform scale 8% off: the joint similarity step takes it up (S), the
    alternation with Umeyama traded it against the coefficients (about 15 mm off, measured)."""
    from facefit.config import load_config, section
    from facefit.register.local import ScanSurface
    from facefit.register.shape_prior import fit_shape_prior, load_shape_prior

    truth = make_subject(5)
    a = np.deg2rad(4.0)
    T = np.eye(4)
    T[:3, :3] = 1.08 * np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T[:3, 3] = [3.0, -2.0, 5.0]
    scan = Mesh(apply_transform(T, truth), head.faces)
    S0 = T.copy()
    S0[:3, :3] /= 1.08
    rc = section(load_config(), "register.prior")
    assert rc.joint_similarity and rc.remove_similarity
    pf = fit_shape_prior(load_shape_prior(head, rc), head.faces, S0, ScanSurface.build(scan), rc,
                         section(load_config(), "register.surface").bind_normal_deg)
    V, S = pf.vertices, pf.similarity
    fm = _face_mask(head)
    # measured 0.33 mm inner face, 0.51 mm whole head; S scale 1.073 (the subject's own size is in S now)
    assert np.linalg.norm(V - scan.vertices, axis=1)[fm].mean() < 1.0
    assert np.linalg.norm(V - scan.vertices, axis=1).mean() < 1.5
    assert abs(np.cbrt(np.linalg.det(S[:3, :3])) - 1.08) < 0.03


def test_fit_cleans_the_scan_with_its_own_cleanup_section(case, head):
    """fit_scan(cfg=...) hands cfg['cleanup'] to the cleanup: a [cleanup] change in the caller's config
    takes effect (it was merged as a whole config, and the defaults won)."""
    import copy

    from facefit.config import load_config
    from facefit.mesh import Mesh
    from facefit.register.fit import fit_scan

    scan, truth, _ = case
    island = scan.vertices.mean(0) + np.array([[0.0, 0.0, 400.0], [4.0, 0.0, 400.0], [0.0, 4.0, 400.0]])
    n = scan.n_vertices
    speck = Mesh(np.vstack([scan.vertices, island]), np.vstack([scan.faces, [[n, n + 1, n + 2]]]),
                 uv=np.vstack([scan.uv, np.zeros((3, 2))]))
    lms = {nm: truth[i] for nm, i in head.points("landmarks").items()}
    cfg = copy.deepcopy(load_config())
    assert fit_scan(speck, lms, cfg=cfg).report["cleanup"]["removed"]["small_pieces"] >= 1  # the island at least
    cfg["cleanup"]["min_piece_area_fraction"] = 0.0
    assert fit_scan(speck, lms, cfg=cfg).report["cleanup"]["removed"]["small_pieces"] == 0


def test_prior_is_stiffer_only_on_coarse_partial_scans():
    """prior_lambda_scale: (spacing / prior_coarse_spacing_mm)^2 on a coarse scan that shows little of
    the head, 1 on a fine one or one that shows all of it, blended in between."""
    from facefit.config import load_config, section
    from facefit.mesh import Mesh
    from facefit.register.fit import prior_lambda_scale
    from facefit.register.local import ScanSurface
    from facefit.synth.scanner import grid_mesh

    rc = section(load_config(), "register.prior")

    def plane(step):
        u, v = np.meshgrid(np.arange(0.0, 200.0 + 1e-9, step), np.arange(0.0, 200.0 + 1e-9, step), indexing="ij")
        V, F, _, _ = grid_mesh(np.stack([u, v, np.zeros_like(u)], -1), np.ones(u.shape, bool), 10.0, wrap=False)
        return ScanSurface.build(Mesh(V, F))

    rng = np.random.default_rng(0)
    on = np.column_stack([rng.uniform(20, 180, (400, 2)), rng.uniform(-2, 2, 400)])   # near the plane
    off = on + [0.0, 0.0, 60.0]                                                        # 60 mm above it
    coarse, fine = plane(3.6), plane(0.8)
    expected = (float(np.median(coarse.spacing)) / rc.coarse_spacing_mm) ** 2
    assert expected > 4.0
    half = np.empty((800, 3))
    half[0::2], half[1::2] = on, off  # [::2] is what it reads: all near
    assert prior_lambda_scale(half, coarse, rc) == 1.0            # a scan that shows all of the head
    alt = np.repeat(np.vstack([on[:200], off[:200]]), 2, axis=0)  # half of it near
    assert np.isclose(prior_lambda_scale(alt, coarse, rc), expected)
    assert prior_lambda_scale(alt, fine, rc) == 1.0               # fine scans keep the loose fit
    mid = np.repeat(np.vstack([on[:280], off[:120]]), 2, axis=0)  # 70 %: half-way blended
    assert np.isclose(prior_lambda_scale(mid, coarse, rc), 1.0 + 0.5 * (expected - 1.0))


def test_a_fit_binding_little_of_the_face_is_refitted_from_the_runner_up_poses(case, head, monkeypatch):
    """When the pose search prefers a wrong pose (a half turn, as on some one-sided scans), the fit binds
    next to nothing of the face; fit_scan then refits from the search's clearly different runner-up
    poses and keeps the one binding the most. Here the search is made to pick the face upside down,
    with the true pose second among the alternatives."""
    from facefit.register import fit as fit_mod
    from facefit.register.rigid import PoseAlternative, RigidPose

    scan, truth, T = case
    turn = np.eye(4)
    turn[:3, :3] = np.diag([-1.0, -1.0, 1.0])  # half a turn about the face's forward axis
    wrong, other = T @ turn, T @ np.diag([1.0, -1.0, -1.0, 1.0])

    def fake_rigid_align(scan, head, cfg, outward=None, face_normal=None, area_normal=None):
        alts = (PoseAlternative(other, 0.2), PoseAlternative(T, 0.2))
        return RigidPose(wrong, 0.3, 0.25, "search", alts, {"winner": "tip"})

    monkeypatch.setattr(fit_mod, "rigid_align", fake_rigid_align)
    r = fit_mod.fit_scan(scan)
    retry = r.report["pose_retry"]
    # the wrong pose's fit either binds next to nothing or fails outright; either way the true pose wins
    assert retry["chosen"] == 2
    assert retry["first_failed"] or retry["face_bound_fractions"][0] < 0.25
    assert round(r.report["face_bound_fraction"], 3) == max(b for b in retry["face_bound_fractions"] if b) > 0.6
    assert np.abs(r.scan_from_head[:3, :3] - T[:3, :3]).max() < 0.2  # the right way up
    assert _landmark_errors(r, truth, head).mean() < 3.0
    # the rigid report is the chosen pose's, with the search's first pick as the runner-up
    assert r.report["rigid"]["source"] == "alternative 2" and r.report["rigid"]["score"] == 0.2
    assert r.report["rigid"]["runner_up_score"] == 0.3
    assert np.isclose(r.report["rigid"]["scale"], np.cbrt(np.linalg.det(T[:3, :3])))  # the chosen pose's own


def test_a_noisy_scan_is_aligned_on_averaged_normals(head):
    """0.5 mm of noise along the normals of a 1 mm scan scatters its triangles' normals by about 40
    degrees: the pose search on them finds nothing that scores like a face. fit_scan then searches on
    the normals averaged over normal_scale_mm, and the fit is right."""
    from facefit.config import load_config, section
    from facefit.errors import FacefitError
    from facefit.mesh import vertex_normals
    from facefit.register.fit import fit_scan
    from facefit.register.local import ScanSurface
    from facefit.register.rigid import rigid_align

    rc = section(load_config(), "register.rigid")
    scan, truth, _ = make_case(3, n_theta=360, n_height=400)
    rng = np.random.default_rng(5)
    noisy = Mesh(scan.vertices + vertex_normals(scan.vertices, scan.faces) * rng.normal(0, 0.5, (scan.n_vertices, 1)),
                 scan.faces, uv=scan.uv)
    own = ScanSurface.build(noisy).outward_face_normals(section(load_config(), "register.surface").rigid_normal_scale_mm)
    with pytest.raises(FacefitError, match="does not look like a face"):
        rigid_align(noisy, head, rc, face_normal=own)
    r = fit_scan(noisy)
    assert "normals" in r.report["rigid"]
    assert _landmark_errors(r, truth, head).mean() < 1.5


@pytest.mark.parametrize("text,message", [
    ("[register.rigid]\nicp_iter = 10\n", "unknown key register.rigid.icp_iter: did you mean icp_iterations?"),
    ("[register]\nprior_lambdas = [1.0]\n", "unknown key register.prior_lambdas: it moved to [register.prior] lambdas"),
    ("[rbf]\nkernel = \"cubic\"\n", "rbf.kernel = 'cubic' is not one of multiquadric"),
    ("[register.rigid]\nkeep_best = -3\n", "register.rigid.keep_best = -3 is outside"),
    ("[register.unfold]\nmax_passes = 2.5\n", "register.unfold.max_passes must be int"),
    ("[register.local]\nhair_from_colour = 3\n", "register.local.hair_from_colour must be bool"),
])
def test_a_bad_user_config_is_refused_before_any_work(tmp_path, capsys, text, message):
    """`facefit --config FILE fit ...` with a misspelt key, an old flat key, a kernel that does not exist,
    a negative count or a wrong type: one line naming the key (and the closest valid name), exit 2,
    and nothing written (the scan is not even read: it does not exist)."""
    from facefit.cli import main

    user = tmp_path / "user.toml"
    user.write_text(text)
    out = tmp_path / "fit"
    rc = main(["--config", str(user), "fit", str(tmp_path / "no_such_scan.obj"), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_every_registration_section_is_typed():
    """The shipped [register.*], [cleanup] and [rbf] sections are exactly the typed ones (a key in the
    TOML that no class declares, or a field without a value, would fail here), and the kernel choices
    are rbf.KERNELS."""
    from facefit import rbf
    from facefit.config import SECTION_CLASSES, load_config
    from facefit.register.config import KERNELS, SECTIONS, fit_config

    cfg = load_config()
    subsections = {f"register.{k}" for k, v in cfg["register"].items() if isinstance(v, dict)}
    assert subsections | {"register", "cleanup", "rbf"} == set(SECTIONS)
    assert all(path in SECTION_CLASSES for path in SECTIONS)
    assert KERNELS == rbf.KERNELS
    fc = fit_config(cfg)
    assert fc.rigid.icp_iterations == cfg["register"]["rigid"]["icp_iterations"]
    # every old flat key's new place exists
    from facefit.register.config import MOVED_KEYS

    for old, new in MOVED_KEYS.items():
        node = cfg
        for part in new.split("."):
            node = node[part]
        assert old.split(".")[-1] not in cfg["register"], old


def test_prior_of_half_the_targets(head):
    """[register.prior] targets_half "a" / "b": the prior spans one of two disjoint halves of the targets
    (makehuman.split_targets), a smaller span than all of them, cached apart from the full prior."""
    from dataclasses import replace

    from facefit.config import load_config, section
    from facefit.register.shape_prior import load_shape_prior

    cfg = section(load_config(), "register.prior")
    full = load_shape_prior(head, cfg).n_components
    a = load_shape_prior(head, replace(cfg, targets_half="a")).n_components
    b = load_shape_prior(head, replace(cfg, targets_half="b")).n_components
    assert 0 < a < full and 0 < b < full and a + b >= full - 5
