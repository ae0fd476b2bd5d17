"""Scans of millions of vertices (register/decimate.py): the grid, the clustering, the subdivision,
the full-resolution closest points, and a fit of a decimated dense scan against the full-resolution fit."""
from __future__ import annotations

import json

import numpy as np
import pytest

from facefit.mesh import Mesh
from facefit.register.decimate import (
    CellGrid,
    cluster_decimate,
    decimate_scan,
    full_resolution_closest,
    needs_decimation,
    subdivide_midpoint,
)


def _sphere(n_sub: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere of radius 100 mm (vertices (n, 3), faces (m, 3)), outward winding."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=100.0, resolution=20)
    return np.asarray(m.vertices), np.asarray(m.triangles).astype(np.int64)


def _linear_uv(v: np.ndarray) -> np.ndarray:
    """uv as an affine function of position: its mean over any vertices is its value at their mean."""
    return np.stack([0.5 + v[:, 0] / 400.0, 0.5 + (v[:, 1] + 0.3 * v[:, 2]) / 500.0], 1)


def test_subdivide_midpoint_quadruples_faces_and_keeps_uv_linear():
    V, F = _sphere()
    V2, F2, T2 = subdivide_midpoint(V, F, _linear_uv(V), times=2)
    assert len(F2) == 16 * len(F)
    n_edges = len(F) * 3 // 2  # a closed mesh
    # the second round splits the first round's edges: each old edge in 2, 3 new ones in each old triangle
    assert len(V2) == len(V) + n_edges + (2 * n_edges + 3 * len(F))
    np.testing.assert_allclose(T2, _linear_uv(V2), atol=1e-12)
    # every new triangle keeps the winding: its normal points away from the centre like the vertices
    c = V2[F2].mean(1)
    n = np.cross(V2[F2[:, 1]] - V2[F2[:, 0]], V2[F2[:, 2]] - V2[F2[:, 0]])
    assert ((n * c).sum(1) > 0).all()


def test_points_near_finds_every_point_within_reach():
    rng = np.random.default_rng(0)
    P = rng.uniform(-50, 50, (20000, 3))
    grid = CellGrid.build(P, 3.0)
    Q = rng.uniform(-55, 55, (40, 3))
    for reach in (0.5, 1.5, 4.0):
        found = set(grid.points_near(Q, reach).tolist())
        d = np.abs(P[None] - Q[:, None]).max(2)  # within the box +- reach
        want = set(np.flatnonzero((d <= reach).any(0)).tolist())
        assert want and want <= found
        # and no point further than a cell beyond the box
        far = np.flatnonzero((d > reach + 3.0 * np.sqrt(3)).all(0))
        assert not (found & set(far.tolist()))


def test_cluster_decimate_keeps_uv_and_surface():
    V, F = _sphere()
    V, F, T = subdivide_midpoint(V, F, _linear_uv(V), times=3)  # ~26k vertices, 1.6 mm edges
    mesh, grid = cluster_decimate(V, F, 6.0, uv=T)
    assert 500 < mesh.n_vertices < len(V) / 8
    np.testing.assert_allclose(mesh.uv, _linear_uv(mesh.vertices), atol=1e-12)  # uv carried along
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(r - 100.0).max() < 1.0  # cell means lie just inside the sphere
    # winding kept (outward), no degenerate or repeated triangles
    c = mesh.vertices[mesh.faces].mean(1)
    n = np.cross(mesh.vertices[mesh.faces[:, 1]] - mesh.vertices[mesh.faces[:, 0]],
                 mesh.vertices[mesh.faces[:, 2]] - mesh.vertices[mesh.faces[:, 0]])
    assert ((n * c).sum(1) > 0).mean() > 0.99
    assert len(np.unique(np.sort(mesh.faces, 1), axis=0)) == len(mesh.faces)
    assert (mesh.faces[:, 0] != mesh.faces[:, 1]).all()


def test_full_resolution_closest_on_the_crop_matches_the_whole_mesh():
    import open3d as o3d

    V, F = _sphere()
    V, F, T = subdivide_midpoint(V, F, _linear_uv(V), times=3)
    full = Mesh(V, F, uv=T)
    dec = decimate_scan(full, 3000)
    q = dec.mesh.vertices[::7]
    c = full_resolution_closest(full, dec.grid, q, 0.5 * dec.cell)
    assert c["crop_faces"] < len(F)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(V.astype(np.float32), F.astype(np.uint32))
    whole = scene.compute_closest_points(o3d.core.Tensor(q.astype(np.float32)))["points"].numpy()
    assert c["within"].mean() > 0.99
    np.testing.assert_allclose(c["point"][c["within"]], whole[c["within"]], atol=1e-3)
    np.testing.assert_allclose(c["uv"], _linear_uv(c["point"]), atol=1e-9)  # uv of the full resolution


@pytest.fixture(scope="module")
def dense_fits(small_db, tmp_path_factory):
    """A low-resolution simulated scan subdivided (4x triangles, as a dense scanner's), fitted at full
    resolution and through the decimation (max_vertices below its size), with its truth landmarks."""
    from facefit.config import load_config
    from facefit.io import read_scan
    from facefit.register.fit import fit_scan

    scan, _ = read_scan(next((small_db / "scans" / "s0000").glob("scan.obj")))
    V, F, T = subdivide_midpoint(scan.vertices, scan.faces, scan.uv, 1)
    dense = Mesh(V, F, uv=T, texture=scan.texture)
    cfg = load_config()
    sr = cfg["scan_resolution"]
    full_cfg = {**cfg, "scan_resolution": {**sr, "max_vertices": 10 * dense.n_vertices}}
    dec_cfg = {**cfg, "scan_resolution": {**sr, "max_vertices": dense.n_vertices - 1,
                                          "target_vertices": max(1000, scan.n_vertices)}}
    truth = json.loads((small_db / "truth" / "s0000" / "landmarks.json").read_text())["landmarks"]
    given = {n: np.asarray(truth[n]) for n in ("en_l", "en_r", "ex_l", "ex_r", "ch_l", "ch_r", "prn", "sto")}
    return dense, fit_scan(dense, given, full_cfg), fit_scan(dense, given, dec_cfg), given


def test_decimated_fit_is_close_to_the_full_resolution_fit(dense_fits):
    dense, full, dec, given = dense_fits
    assert needs_decimation(dense, {"scan_resolution": {"max_vertices": dense.n_vertices - 1}})
    assert "scan_resolution" not in full.report
    sr = dec.report["scan_resolution"]
    assert sr["fitted_vertices"] < dense.n_vertices / 2 and sr["full_vertices"] == dense.n_vertices
    assert dec.report["scan_vertices"] == dense.n_vertices
    assert sr["moved_to_full_resolution"] > 0.9 * dec.bound.sum() - len(given)
    assert dec.report["foldovers"] <= full.report["foldovers"]  # the move onto the dense surface folds nothing
    names = sorted(full.landmarks)
    d = np.array([np.linalg.norm(full.landmarks[n] - dec.landmarks[n]) for n in names])
    # a low-resolution scan (17k vertices, ~2 mm apart) doubled and decimated to about its own size: the
    # copy is coarse, so the fits part by 0.3 mm on average (an eyelid point by 2 mm); a dense scan's
    # copy (2.5M -> 200k vertices) much less (docs/fit_speed.md)
    assert d.mean() < 0.5 and np.quantile(d, 0.9) < 1.0 and d.max() < 3.0, (d.mean(), d.max())
    for n, p in given.items():  # given points stay pinned
        i = dec.landmarks[n]
        assert np.linalg.norm(i - p) < 0.2, n


def test_decimated_fit_takes_uv_and_points_from_the_full_resolution(dense_fits):
    dense, full, dec, _ = dense_fits
    from facefit.register.local import ScanSurface

    b = dec.bound & np.isfinite(dec.uv).all(1)
    assert b.mean() > 0.3
    surf = ScanSurface.build(dense)
    c = surf.closest(dec.vertices[b])
    on = c["distance"] < 1e-4  # bound vertices lie on the full-resolution surface ...
    assert on.mean() > 0.95
    np.testing.assert_allclose(dec.uv[b][on], c["uv"][on], atol=1e-5)  # ... with its uv there


def test_bad_scan_resolution_config_exits_2(tmp_path, capsys, small_db):
    from facefit.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text("[scan_resolution]\nreach_cells = -1.0\n")
    scan = next((small_db / "scans" / "s0000").glob("scan.obj"))
    rc = main(["--config", str(bad), "fit", str(scan), "--out", str(tmp_path / "fit")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "reach_cells" in err[0]
    assert not (tmp_path / "fit" / "fit.ply").exists()


def test_dense_scan_through_the_command_keeps_the_contract(tmp_path, small_db):
    """`facefit fit` on a dense binary PLY (decimated inside): fit.ply, landmarks.json with every model
    landmark (n and se among them), report.json saying what the decimation did."""
    from facefit.cli import main
    from facefit.generic import load_generic_head
    from facefit.io import read_scan, write_mesh

    scan, _ = read_scan(next((small_db / "scans" / "s0001").glob("scan.obj")))
    V, F, T = subdivide_midpoint(scan.vertices, scan.faces, scan.uv, 1)
    path = tmp_path / "dense.ply"
    write_mesh(path, Mesh(V, F, uv=T, texture=scan.texture))
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[scan_resolution]\nmax_vertices = {len(V) - 1}\ntarget_vertices = {max(1000, scan.n_vertices // 2)}\n")
    out = tmp_path / "fit"
    assert main(["--config", str(cfg), "fit", str(path), "--out", str(out)]) == 0
    lms = json.loads((out / "landmarks.json").read_text())["landmarks"]
    assert set(load_generic_head().points("landmarks")) == set(lms) and {"n", "se"} <= set(lms)
    rep = json.loads((out / "report.json").read_text())
    assert rep["scan_resolution"]["full_vertices"] == len(V)
    assert rep["seconds"]["decimate"] > 0 and (out / "fit.ply").is_file()


def test_truncated_dense_ply_exits_2(tmp_path, capsys):
    """A binary PLY cut short (a copy interrupted mid-way) is refused in one line before any work."""
    from facefit.cli import main
    from facefit.io import write_mesh

    V, F = _sphere()
    V, F, T = subdivide_midpoint(V, F, _linear_uv(V), times=2)
    path = tmp_path / "dense.ply"
    write_mesh(path, Mesh(V, F, uv=T))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    rc = main(["fit", str(path), "--out", str(tmp_path / "fit")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "truncated" in err[0]
    assert not (tmp_path / "fit" / "fit.ply").exists()
