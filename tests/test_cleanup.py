"""facefit.cleanup: each defect injected into a clean head-sized mesh is counted and removed, the good part kept."""
from __future__ import annotations

import json

import numpy as np
import pytest

from facefit.cleanup import clean_scan, duplicate_triangles, isolated_vertices, triangle_max_edge
from facefit.cli import main
from facefit.errors import FacefitError
from facefit.io import read_scan, write_mesh
from facefit.mesh import Mesh


def good_mesh() -> Mesh:
    """An open face-like surface: a 200 x 260 mm height field on a 40 x 52 grid, with uv and colours."""
    nx, ny = 40, 52
    x, y = np.meshgrid(np.linspace(-100, 100, nx), np.linspace(0, 260, ny))
    z = 60.0 * np.exp(-(x**2 + (y - 130) ** 2) / 9000.0)
    v = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    uv = np.column_stack([(x.ravel() + 100) / 200, y.ravel() / 260])
    cols = np.column_stack([uv, np.full(len(uv), 0.5)])
    tex = np.zeros((8, 8, 3), np.uint8)
    return Mesh(v, faces, uv=uv, vertex_colors=cols, texture=tex)


def corrupted(good: Mesh):
    """The good mesh with every kind of defect added; returns (mesh, what was added)."""
    v, f, uv, col = good.vertices.copy(), good.faces.copy(), good.uv.copy(), good.vertex_colors.copy()
    n = len(v)
    added = {}
    # 1. NaN vertices, each with a face
    nan_v = np.array([[np.nan, 0, 0], [0, np.inf, 0]])
    nan_idx = np.arange(n, n + 2)
    v, uv, col = np.vstack([v, nan_v]), np.vstack([uv, [[0, 0]] * 2]), np.vstack([col, [[0, 0, 0]] * 2])
    f = np.vstack([f, [[0, 1, nan_idx[0]], [1, 2, nan_idx[1]]]])
    added["nonfinite"] = 2
    # 2. duplicate vertices: copies of vertices 100..104 (same uv/colour), faces re-pointed to the copies
    src = np.arange(100, 105)
    dup_idx = np.arange(len(v), len(v) + len(src))
    v, uv, col = np.vstack([v, v[src]]), np.vstack([uv, uv[src]]), np.vstack([col, col[src]])
    lut = np.arange(len(v))
    lut[src] = dup_idx
    first_faces = np.flatnonzero(np.isin(f, src).any(axis=1))[:4]
    f[first_faces] = lut[f[first_faces]]
    added["duplicate_vertices"] = len(src)
    # 3. duplicate triangles (one flipped) and a degenerate one
    f = np.vstack([f, f[10], f[20][::-1], [[5, 5, 6]]])
    added["duplicate_triangles"], added["degenerate"] = 2, 1
    # 4. a floating island: a small triangle fan 150 mm in front
    c = len(v)
    island = np.array([[0, 130, 210], [4, 130, 210], [0, 134, 210], [-4, 130, 210]])
    v = np.vstack([v, island])
    uv, col = np.vstack([uv, np.zeros((4, 2))]), np.vstack([col, np.zeros((4, 3))])
    f = np.vstack([f, [[c, c + 1, c + 2], [c, c + 2, c + 3]]])
    added["island_faces"], added["island_vertices"] = 2, 4
    # 5. a spike: one interior vertex pulled 200 mm out
    spike = 26 * 40 + 20
    v[spike, 2] += 200.0
    added["spike_vertex"] = spike
    # 6. a sliver across a depth jump: a triangle joining far-apart vertices
    f = np.vstack([f, [[0, 39, 51 * 40]]])
    added["long_edge_faces"] = 1
    return Mesh(v, f, uv=uv, vertex_colors=col, texture=good.texture), added


def test_clean_scan_counts_and_removes_each_defect():
    good = good_mesh()
    bad, added = corrupted(good)
    out, rep = clean_scan(bad)
    r = rep["removed"]
    assert r["nonfinite_vertices"] == added["nonfinite"] and r["nonfinite_faces"] == 2
    assert r["duplicate_vertices"] == added["duplicate_vertices"]
    assert r["duplicate_triangles"] == added["duplicate_triangles"]
    assert r["degenerate_triangles"] == added["degenerate"]
    assert r["outlier_vertices"] == 1 and r["outlier_faces"] == 6  # the spike and its 1-ring
    assert r["spike_triangles"] == added["long_edge_faces"]
    assert r["small_pieces"] == 1 and r["small_piece_triangles"] == added["island_faces"]
    assert r["unreferenced_vertices"] == added["island_vertices"]
    # the good part intact: every good vertex but the spike, with its own uv and colour
    assert out.n_vertices == good.n_vertices - 1
    keep = np.setdiff1d(np.arange(good.n_vertices), [added["spike_vertex"]])
    assert np.array_equal(out.vertices, good.vertices[keep])
    assert np.array_equal(out.uv, good.uv[keep]) and np.array_equal(out.vertex_colors, good.vertex_colors[keep])
    assert np.array_equal(out.texture, good.texture)
    # every good face not touching the spike survives, no other face
    good_faces = {tuple(sorted(t)) for t in good.faces.tolist() if added["spike_vertex"] not in t}
    remap = np.full(good.n_vertices, -1)
    remap[keep] = np.arange(len(keep))
    expected = {tuple(sorted(remap[list(t)])) for t in good_faces}
    assert {tuple(sorted(t)) for t in out.faces.tolist()} == expected
    assert rep["output"] == {"vertices": out.n_vertices, "faces": len(out.faces)}


def test_clean_mesh_is_unchanged():
    good = good_mesh()
    out, rep = clean_scan(good)
    assert not any(rep["removed"].values())
    assert np.array_equal(out.vertices, good.vertices) and np.array_equal(out.faces, good.faces)


def test_step_functions():
    good = good_mesh()
    f = np.vstack([good.faces, good.faces[:3][:, ::-1]])
    assert duplicate_triangles(f).sum() == 3 and not duplicate_triangles(f)[: len(good.faces)].any()
    v = good.vertices.copy()
    v[500, 2] += 300
    iso = isolated_vertices(v, good.faces, 6 * 5.2)
    assert np.flatnonzero(iso).tolist() == [500]
    assert triangle_max_edge(good.vertices, good.faces).max() < 10.0


def test_point_cloud_outliers():
    g = good_mesh().vertices
    far = np.array([[0, 130, 400], [300, 500, -200], [-250, -300, 50]], float)
    pts = np.vstack([g, g[:7], far, [[np.nan, 1, 2]]])
    out, rep = clean_scan(Mesh(pts))
    r = rep["removed"]
    assert r["nonfinite_vertices"] == 1 and r["duplicate_vertices"] == 7
    assert r["outlier_vertices"] >= 3
    # the far points are gone, (nearly) all the surface kept
    assert not np.isin(far, out.vertices).all(axis=1).any()
    assert out.n_vertices >= len(g) - 0.01 * len(g)


def test_clean_refuses_empty_result():
    with pytest.raises(FacefitError, match="NaN or infinite"):
        clean_scan(Mesh(np.full((3, 3), np.nan), [[0, 1, 2]]))


def test_clean_cli(tmp_path, capsys):
    bad, added = corrupted(good_mesh())
    write_mesh(tmp_path / "scan.obj", bad.copy(vertices=bad.vertices / 10.0), units="cm")
    rc = main(["clean", str(tmp_path / "scan.obj"), "--out", str(tmp_path / "clean.ply")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "removed 2 nonfinite vertices" in out and "removed 1 small pieces" in out
    rep = json.loads((tmp_path / "clean.json").read_text())
    assert rep["units"] == "cm" and rep["removed"]["spike_triangles"] == 1
    cleaned, info = read_scan(tmp_path / "clean.ply")
    assert info["units"] == "cm" and cleaned.n_vertices == good_mesh().n_vertices - 1
    assert np.isfinite(cleaned.vertices).all() and cleaned.uv is not None
    # bad input: exit 2, one line
    assert main(["clean", str(tmp_path / "missing.obj"), "--out", str(tmp_path / "x.ply")]) == 2
    err = capsys.readouterr().err
    assert "not found" in err and len(err.strip().splitlines()) == 1


def test_clean_refuses_the_whole_config():
    from facefit.config import load_config

    with pytest.raises(FacefitError, match=r"\[cleanup\] section"):
        clean_scan(good_mesh(), load_config())


def _patch(corner, side_mm: float, flip: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A flat square (vertices (16, 3), faces (18, 3)) facing +z (-z when flip), with corner its lowest corner."""
    u, v = np.meshgrid(np.linspace(0, side_mm, 4), np.linspace(0, side_mm, 4))
    P = np.column_stack([u.ravel(), v.ravel(), np.zeros(16)]) + corner
    i = np.arange(16).reshape(4, 4)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    F = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return P, F[:, ::-1] if flip else F


def test_a_small_piece_near_the_face_is_kept_and_far_junk_goes():
    """A frontal scan sees an ear as a piece of its own, tens of mm behind the cheek: a piece of 1 % of
    the face 40 mm off it is data and stays; the same piece 200 mm away is junk and goes."""
    good = good_mesh()
    area = 200.0 * 260.0
    side = float(np.sqrt(0.01 * area))
    near_v, near_f = _patch([140.0, 100.0, 0.0], side)      # 40 mm beside the mesh's x = 100 edge
    far_v, far_f = _patch([300.0, 100.0, 0.0], side)        # 200 mm beside it
    n = good.n_vertices
    mesh = Mesh(np.vstack([good.vertices, near_v, far_v]), np.vstack([good.faces, near_f + n, far_f + n + 16]))
    out, rep = clean_scan(mesh)
    assert rep["removed"]["small_pieces"] == 1 and rep["removed"]["small_piece_triangles"] == len(far_f)
    assert rep["near_pieces_kept"] == 1
    assert out.n_vertices == n + 16 and (out.vertices[:, 0] > 139.0).sum() == 16
    assert not (out.vertices[:, 0] > 299.0).any()
    # the rule is the config's: without the near-piece allowance both go
    _, rep0 = clean_scan(mesh, {"near_piece_gap_mm": 0.0})
    assert rep0["removed"]["small_pieces"] == 2 and rep0["near_pieces_kept"] == 0


def test_small_junk_wound_the_other_way_does_not_turn_the_scan_inside_out():
    """The convex-hull winding test is area weighted over the hull's faces, and a scan's own hull faces
    are few: a flipped junk patch of 1 % of the area in front of the face outvotes them. The fit decides
    the winding on the large pieces (and the cleanup keeps such a patch when it is near the face)."""
    from facefit.cleanup import clean, large_piece_faces
    from facefit.register.local import ScanSurface

    good = good_mesh()
    side = float(np.sqrt(0.01 * 200.0 * 260.0))
    P, F = _patch([-side / 2, 130.0 - side / 2, 100.0], side, flip=True)
    n = good.n_vertices
    mesh = Mesh(np.vstack([good.vertices, P]), np.vstack([good.faces, F + n]))
    assert ScanSurface.build(good).outward
    assert not ScanSurface.build(mesh).outward  # the junk alone decides
    large = large_piece_faces(mesh, 0.05)
    assert large is not None and large.sum() == len(good.faces) and not large[len(good.faces):].any()
    assert ScanSurface.build(mesh, winding_faces=large).outward
    # the cleanup keeps the patch (near the face) and says which faces are the large pieces'
    cleaned = clean(mesh)
    assert cleaned.report["near_pieces_kept"] == 1
    np.testing.assert_array_equal(cleaned.large_faces, large_piece_faces(cleaned.mesh, 0.05))
    assert clean(good).large_faces is None  # nothing kept for being near: no second look


def test_large_faces_come_from_the_one_labelling_of_the_pieces():
    """clean() labels the pieces once: its large_faces (the faces of the pieces that decide the
    orientation) equal a fresh labelling of the cleaned mesh's, with far junk removed before them
    in the face list and a near piece kept among them (faces and vertices renumbered)."""
    from facefit.cleanup import clean, large_piece_faces

    good = good_mesh()
    side = float(np.sqrt(0.01 * 200.0 * 260.0))
    far_p, far_f = _patch([-side / 2, 130.0, 400.0], side)  # 300 mm in front: junk
    near_p, near_f = _patch([-side / 2, 130.0 - side / 2, 100.0], side)  # 40 mm in front: kept
    n = good.n_vertices
    V = np.vstack([far_p, good.vertices, near_p])
    F = np.vstack([far_f, good.faces + 16, near_f + 16 + n])
    cleaned = clean(Mesh(V, F))
    assert cleaned.report["near_pieces_kept"] == 1 and cleaned.report["removed"]["small_pieces"] == 1
    assert len(cleaned.mesh.faces) == len(good.faces) + len(near_f)
    fresh = large_piece_faces(cleaned.mesh, 0.05)
    np.testing.assert_array_equal(cleaned.large_faces, fresh)
    assert fresh.sum() == len(good.faces) and not fresh[len(good.faces):].any()
