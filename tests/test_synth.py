"""The simulated scan database: population, albedo, scanner and `facefit make-db` (low resolution fixtures)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from facefit.config import load_config, section
from facefit.errors import FacefitError


@pytest.fixture(scope="module")
def db(facefit_home, tmp_path_factory):
    from facefit.synth.make_db import make_db

    out = tmp_path_factory.mktemp("synth") / "db"
    report = make_db(out, n=2, seed=3, workers=1, resolution="low")
    assert [r["id"] for r in report] == ["s0000", "s0001"] and not [r for r in report if "error" in r], report
    return out


def _scan(db, sid):
    from facefit.io import read_scan

    return read_scan(db / "scans" / sid / "scan.obj")[0]


def _pose(db, sid):
    return np.array(json.loads((db / "truth" / sid / "pose.json").read_text())["scan_from_subject"])


def test_files_exist_and_parse(db):
    from facefit.io import read_mesh
    from facefit.pipeline.catalog import Catalog

    for sid in ("s0000", "s0001"):
        for name in ("scan.obj", "scan.mtl", "scan.png"):
            assert (db / "scans" / sid / name).is_file()
        for name in ("head.ply", "landmarks.json", "pose.json", "subject.json", "albedo.png"):
            assert (db / "truth" / sid / name).is_file()
        subject = json.loads((db / "truth" / sid / "subject.json").read_text())
        assert subject["id"] == sid
        lm = json.loads((db / "truth" / sid / "landmarks.json").read_text())
        assert lm["units"] == "mm" and "prn" in lm["landmarks"]
        assert read_mesh(db / "truth" / sid / "head.ply").n_vertices > 0
    assert sorted(s["scan_id"] for s in Catalog(db).scans()) == ["s0000", "s0001"]


def test_grid_shape_and_vertex_count(db):
    cfg = load_config()["scanner"]
    m = _scan(db, "s0000")
    assert m.texture.shape == (cfg["rows_low"], cfg["columns_low"], 3)
    # every vertex is a grid cell (plus seam copies of the first column)
    assert 0.3 * cfg["rows_low"] * cfg["columns_low"] < m.n_vertices <= cfg["rows_low"] * (cfg["columns_low"] + 1)
    assert len(m.faces) > m.n_vertices  # a connected range surface, not loose points
    assert m.uv.min() >= 0.0 and m.uv.max() <= 1.0


def test_truth_has_generic_topology(db):
    from facefit.generic import load_generic_head
    from facefit.io import read_mesh

    head = load_generic_head()
    truth = read_mesh(db / "truth" / "s0000" / "head.ply")
    assert truth.n_vertices == head.n_vertices
    np.testing.assert_array_equal(truth.faces, head.faces)


def test_pose_rigid_and_truth_on_scan(db):
    import open3d as o3d

    from facefit.generic import load_generic_head
    from facefit.io import read_mesh

    for sid in ("s0000", "s0001"):
        T = _pose(db, sid)
        R = T[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert abs(np.linalg.det(R) - 1) < 1e-9
        scan = _scan(db, sid)
        truth = read_mesh(db / "truth" / sid / "head.ply")
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(scan.vertices.astype(np.float32), scan.faces.astype(np.uint32))
        face_v = truth.vertices[load_generic_head().region("nose")]
        d = scene.compute_distance(o3d.core.Tensor(face_v.astype(np.float32))).numpy()
        scanned = d < 5.0  # where the scan has a surface nearby (not in a hole)
        assert scanned.mean() > 0.5
        assert np.median(d[scanned]) < 1.0


def test_subjects_differ_and_seed_is_deterministic(facefit_home):
    from facefit.synth.population import sample_subject, sample_subjects, subject_base_vertices

    a, b = sample_subjects(2, seed=5)
    va, vb = subject_base_vertices(a), subject_base_vertices(b)
    assert np.abs(va - vb).max() > 5.0
    assert sample_subject(1, seed=5) == b  # subject i does not depend on n
    np.testing.assert_array_equal(subject_base_vertices(sample_subject(0, seed=5)), va)
    assert sample_subject(0, seed=6) != a


def test_same_seed_same_scan(facefit_home):
    from facefit.synth.population import sample_subject, subject_base_vertices
    from facefit.synth.scanner import scan_subject

    p = sample_subject(0, seed=11)
    s1, _ = scan_subject(subject_base_vertices(p), p, "low")
    s2, _ = scan_subject(subject_base_vertices(p), p, "low")
    np.testing.assert_array_equal(s1.mesh.vertices, s2.mesh.vertices)
    np.testing.assert_array_equal(s1.mesh.texture, s2.mesh.texture)
    np.testing.assert_array_equal(s1.scan_from_subject, s2.scan_from_subject)


def _subject_frame_scan(db, sid):
    from facefit.mesh import apply_transform

    m = _scan(db, sid)
    return apply_transform(np.linalg.inv(_pose(db, sid)), m.vertices), m


def test_no_data_under_the_chin(db):
    import open3d as o3d

    from facefit.generic import load_generic_head
    from facefit.io import read_mesh
    from facefit.mesh import apply_transform, vertex_normals

    head = load_generic_head()
    T = _pose(db, "s0000")
    truth = apply_transform(np.linalg.inv(T), read_mesh(db / "truth" / "s0000" / "head.ply").vertices)
    n = vertex_normals(truth, head.faces)
    lm = json.loads((db / "truth" / "s0000" / "landmarks.json").read_text())["landmarks"]
    gn = apply_transform(np.linalg.inv(T), np.array([lm["gn"]]))[0]
    under = (n[:, 1] < -0.7) & (truth[:, 1] < gn[1] + 2) & (truth[:, 1] > gn[1] - 40) & (truth[:, 2] > gn[2] - 60)
    nose = head.region("nose")
    pts, m = _subject_frame_scan(db, "s0000")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(pts.astype(np.float32), m.faces.astype(np.uint32))

    def covered(p):
        return (scene.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy() < 2.0).mean()

    covered_under, covered_nose = covered(truth[under]), covered(truth[nose])
    assert under.sum() > 10
    assert covered_nose > 0.7  # the check can see data where there is some ...
    assert covered_under < 0.3  # ... and there is (almost) none under the chin


def _color_at(mesh, points):
    from scipy.spatial import cKDTree

    _, i = cKDTree(mesh.vertices).query(points)
    uv = mesh.uv[i]
    h, w = mesh.texture.shape[:2]
    x = np.clip((uv[:, 0] * w).astype(int), 0, w - 1)
    y = np.clip(((1 - uv[:, 1]) * h).astype(int), 0, h - 1)
    return mesh.texture[y, x].astype(float) / 255


def test_colours_skin_at_nose_cap_on_top(db):
    from facefit.synth.albedo import skin_color

    cfg = section(load_config(), "synth")
    for sid in ("s0000", "s0001"):
        subject = json.loads((db / "truth" / sid / "subject.json").read_text())
        lm = json.loads((db / "truth" / sid / "landmarks.json").read_text())["landmarks"]
        m = _scan(db, sid)
        nose = _color_at(m, np.array([lm["prn"]]))[0]
        skin = skin_color(subject["skin_tone"], cfg)
        assert np.abs(nose - skin).max() < 0.2, (nose, skin)
        # the vertex (top of the head): cap colour, scanned near it from the sides
        top = np.array([lm["v"]])
        T = _pose(db, sid)
        down = T[:3, :3] @ np.array([0.0, -25.0, 0.0])  # a little below the vertex, still under the cap
        cap = _color_at(m, top + down)[0]
        assert np.abs(cap - np.asarray(subject["cap_color"])).max() < 0.2, (cap, subject["cap_color"])


def test_make_db_skips_complete_scans(db):
    from facefit.pipeline.catalog import Catalog
    from facefit.synth.make_db import make_db

    mtime = (db / "scans" / "s0000" / "scan.obj").stat().st_mtime_ns
    report = make_db(db, n=2, seed=3, workers=1, resolution="low")
    assert [(r["id"], r["skipped"]) for r in report] == [("s0000", True), ("s0001", True)]
    assert (db / "scans" / "s0000" / "scan.obj").stat().st_mtime_ns == mtime
    assert Catalog(db).counts("make-db") == {"cached": 2}
    # a lost catalog is rebuilt from the complete folders
    (db / "catalog.sqlite").unlink()
    for extra in ("catalog.sqlite-wal", "catalog.sqlite-shm"):
        (db / extra).unlink(missing_ok=True)
    make_db(db, n=2, seed=3, workers=1, resolution="low")
    assert [s["scan_id"] for s in Catalog(db).scans()] == ["s0000", "s0001"]


def test_bad_input_messages(tmp_path, facefit_home):
    from facefit.synth.make_db import make_db
    from facefit.synth.population import sample_subjects

    with pytest.raises(FacefitError):
        sample_subjects(-1)
    with pytest.raises(FacefitError):
        make_db(tmp_path / "x", n=1, resolution="huge")


def _front_hits(db, sid, xy, z0):
    """Cast rays along -z (subject frame) at xy (k, 2) from z0 onto scan sid: (hit z (k,), colour (k, 3))."""
    import open3d as o3d

    pts, m = _subject_frame_scan(db, sid)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(pts.astype(np.float32), m.faces.astype(np.uint32))
    rays = np.zeros((len(xy), 6), np.float32)
    rays[:, :2], rays[:, 2], rays[:, 5] = xy, z0, -1.0
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy()
    hit = np.isfinite(t)
    prim = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), 0)
    b = ans["primitive_uvs"].numpy()
    bary = np.stack([1 - b[:, 0] - b[:, 1], b[:, 0], b[:, 1]], 1)
    uv = np.einsum("ij,ijk->ik", bary, m.uv[m.faces[prim]])
    h, w = m.texture.shape[:2]
    x = np.clip((uv[:, 0] * w).astype(int), 0, w - 1)
    y = np.clip(((1 - uv[:, 1]) * h).astype(int), 0, h - 1)
    return np.where(hit, z0 - t, -np.inf), m.texture[y, x].astype(float) / 255


def _subject_landmarks(db, sid):
    from facefit.mesh import apply_transform

    lm = json.loads((db / "truth" / sid / "landmarks.json").read_text())["landmarks"]
    inv = np.linalg.inv(_pose(db, sid))
    return {k: apply_transform(inv, np.array([v]))[0] for k, v in lm.items()}


def test_eyelids_are_skin_not_cap(db):
    """Seen from the front, the eyelids and the skin around the eyes are scanned skin: no cap colour
    (a hole there shows the cap on the inside of the back of the head) and no holes."""
    for sid in ("s0000", "s0001"):
        subject = json.loads((db / "truth" / sid / "subject.json").read_text())
        lm = _subject_landmarks(db, sid)
        xy = []
        for side in ("l", "r"):
            x0, x1 = sorted([lm[f"en_{side}"][0], lm[f"ex_{side}"][0]])
            # the lids above and below the palpebral fissure (the eyeball itself may drop out, as in real scans)
            ys = np.concatenate([np.linspace(lm[f"ps_{side}"][1] + 1.5, lm[f"ps_{side}"][1] + 8.0, 4),
                                 np.linspace(lm[f"pi_{side}"][1] - 4.0, lm[f"pi_{side}"][1] - 1.5, 2)])
            X, Y = np.meshgrid(np.linspace(x0, x1, 12), ys)
            xy.append(np.stack([X.ravel(), Y.ravel()], 1))
        xy = np.concatenate(xy)
        z, col = _front_hits(db, sid, xy, lm["prn"][2] + 50.0)
        front = z > lm["en_l"][2] - 15.0  # on the face, not through a hole onto the back of the head
        assert front.mean() > 0.9, front.mean()
        cap = np.abs(col - np.asarray(subject["cap_color"]) * 0.85).max(1) < 0.12
        assert (cap & front).mean() < 0.02


def test_mouth_closed_in_scan(db):
    """Rays at the stomion (and along the lip line) hit the scan at the lips: the mouth opening is closed."""
    for sid in ("s0000", "s0001"):
        lm = _subject_landmarks(db, sid)
        sto, chl, chr_ = lm["sto"], lm["ch_l"], lm["ch_r"]
        t = np.linspace(0.3, 0.7, 7)[:, None]  # the central lip line (the corners are deep creases)
        line = np.concatenate([sto[None, :2], (1 - t) * chr_[:2] + t * chl[:2]])
        z, _ = _front_hits(db, sid, line, lm["prn"][2] + 50.0)
        assert np.abs(z[0] - sto[2]) < 3.0, (z[0], sto[2])
        # at the fixtures' low resolution (5 mm columns) a depth jump near the corners may still cut a triangle
        assert (z > sto[2] - 10.0).mean() >= 0.75, z - sto[2]


# --- the fast paths give what the plain computations give -------------------------------------


def test_obj_number_text_equals_percent_formatting():
    from facefit.io.text import format_rows as _format_rows
    from facefit.io.text import format_rows_pairs as _format_rows_pairs

    rng = np.random.default_rng(11)
    x = np.concatenate([rng.normal(0, 200, (3000, 3)), rng.random((300, 3)) * 1e-3 - 5e-4,
                        [[0.0, -0.0, -1e-9], [0.5, 1.5, 2.5], [999.9999996, -0.0000005, 12345678.9]]])
    for d in (0, 2, 4, 6, 7):
        row = "v " + " ".join([f"%.{d}f"] * 3) + "\n"
        assert _format_rows("v ", x, f"%.{d}f") == (row * len(x)) % tuple(x.ravel().tolist())
    f = np.concatenate([rng.integers(0, 200000, (2000, 3)), [[1, 9, 10], [99, 100, 1000]]])
    assert _format_rows("f ", f, "%d") == ("f %d %d %d\n" * len(f)) % tuple(f.ravel().tolist())
    pairs = ("f %d/%d %d/%d %d/%d\n" * len(f)) % tuple(np.repeat(f, 2, axis=1).ravel().tolist())
    assert _format_rows_pairs(f).decode("ascii") == pairs
    # values the digit tables cannot write fall back to %-formatting
    assert _format_rows("v ", np.array([[np.nan, np.inf, 1e300]]), "%.2f") == "v nan inf %.2f\n" % 1e300


def test_stacked_targets_match_adding_each_target(facefit_home):
    from facefit import makehuman as mh
    from facefit.synth.population import (
        apply_targets,
        local_weights,
        macro_weights,
        population_target_names,
        sample_subject,
    )

    params = sample_subject(4, seed=2)
    base = mh.load_base_mesh()["vertices"]
    for weights in (macro_weights(params), local_weights(params)):
        expect = np.array(base, copy=True)
        for name, w in weights.items():
            idx, d = mh.load_target(name)
            np.add.at(expect, idx, w * d)
        assert np.abs(expect - base).max() > 0.5  # the targets do move the mesh
        np.testing.assert_allclose(apply_targets(base, weights, population_target_names()), expect, atol=1e-9)
        np.testing.assert_allclose(apply_targets(base, weights), expect, atol=1e-9)
    with pytest.raises(FacefitError, match="not among the stacked targets"):
        apply_targets(base, {"nose/not-a-target": 1.0}, population_target_names())


def test_grid_mesh_matches_per_triangle_test():
    from facefit.synth.scanner import grid_mesh

    rng = np.random.default_rng(5)
    rows, cols = 9, 12
    th = 2 * np.pi * (np.arange(cols) + 0.5) / cols
    r = 100 + rng.normal(0, 0.5, (rows, cols))
    r[4:6, 3:5] += 30.0  # a depth jump
    pts = np.stack([r * np.sin(th), np.broadcast_to(np.arange(rows)[:, None] * 5.0, (rows, cols)), r * np.cos(th)], -1)
    valid = rng.random((rows, cols)) > 0.15
    limit = np.full((rows, cols), 3.0 * 2 * np.pi * 100 / cols)
    v, f, uv, gi = grid_mesh(pts, valid, limit)
    # the plain way: every candidate triangle of the wrapped grid, tested on its own edges
    P = np.concatenate([pts, pts[:, :1]], 1).reshape(-1, 3)
    V = np.concatenate([valid, valid[:, :1]], 1).ravel()
    L = np.concatenate([limit, limit[:, :1]], 1).ravel()
    idx = np.arange(rows * (cols + 1)).reshape(rows, cols + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    cand = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    keep = [t for t in cand if V[t].all() and all(np.linalg.norm(P[t[i]] - P[t[(i + 1) % 3]]) <= L[t].max()
                                                 for i in range(3))]
    expect = np.array(keep)
    used = np.unique(expect)
    np.testing.assert_array_equal(v, P[used])
    np.testing.assert_array_equal(used[f], expect)
    assert 0 < len(f) < len(cand)
    assert (gi[valid] >= 0).mean() > 0.9 and (gi[~valid] < 0).all()


def test_albedo_texels_and_brows(facefit_home):
    from facefit import makehuman as mh
    from facefit.synth import albedo as alb

    base = mh.load_base_mesh()["vertices"]
    prim, bary = alb.uv_raster(64)
    tris, _ = alb.body_triangles()
    pos, ok = alb.texel_positions(base, 64)
    np.testing.assert_array_equal(ok, prim >= 0)
    np.testing.assert_allclose(pos[ok], np.einsum("ij,ijk->ik", bary[ok], base[tris[prim[ok]]]), atol=1e-9)
    # the brows: dark above the eyes, exactly nothing beside or behind them
    cfg = section(load_config(), "synth")
    eyes = alb.eye_centers(base)
    above = eyes + [0.0, cfg.brow_height_mm + 2.0, 8.0]
    far = np.array([[0.0, eyes[0, 1] - 60.0, eyes[0, 2]], eyes[0] + [cfg.brow_half_width_mm + 1, 18.0, 5.0],
                    eyes[0] + [0.0, 18.0, -20.0]])
    m = alb.brow_mask(np.concatenate([above, far]), eyes, cfg)
    assert (m[:2] > 0.4).all() and (m[2:] == 0).all()


def test_head_frame_covers_the_head():
    from facefit.synth.figures import head_frame

    rng = np.random.default_rng(0)
    v = rng.uniform([-80, -160, -90], [80, 150, 110], (5000, 3))
    c, ext = head_frame(v)
    np.testing.assert_allclose(c, [0, -5, 10], atol=3)
    assert 310 < ext < 340
    with pytest.raises(FacefitError):
        head_frame(np.zeros((2, 3)))


def test_free_form_variation_is_smooth_and_outside_the_targets():
    """Subjects carry a smooth displacement beyond MakeHuman's targets (so a target-based prior does not
    meet its own model in the test data): a few mm at most, varying slowly between neighbours."""
    from facefit.generic import load_generic_head
    from facefit.mesh import edges_unique
    from facefit.synth.population import sample_subject, subject_base_vertices

    head = load_generic_head()
    p = sample_subject(5, seed=11)
    assert len(p["free_form"]) > 0
    plain = dict(p, free_form=[])
    d = head.from_base(subject_base_vertices(p)) - head.from_base(subject_base_vertices(plain))
    mag = np.linalg.norm(d, axis=1)
    assert 0.3 < mag.max() < 8.0
    e = edges_unique(head.faces)
    jump = np.linalg.norm(d[e[:, 0]] - d[e[:, 1]], axis=1)
    length = np.linalg.norm(head.vertices[e[:, 0]] - head.vertices[e[:, 1]], axis=1)
    assert (jump / length).max() < 0.3  # neighbours move together (small strain): a smooth field, no noise
    assert sample_subject(5, seed=11)["free_form"] == p["free_form"]
