"""The last step of the fit: triangles flipped against the generic head are turned back (local.unfold_triangles)."""
from __future__ import annotations

import numpy as np

from facefit.mesh import face_normals
from facefit.register.local import unfold_triangles
from facefit.synth.scanner import grid_mesh


def _creased_grid():
    """A 12 x 12 mm grid (reference, flat) and a copy with two vertices pushed across their neighbours."""
    u, v = np.meshgrid(np.arange(12.0), np.arange(12.0), indexing="ij")
    ref = np.stack([u, v, 0.2 * np.sin(u / 3.0)], -1)
    vertices, faces, _, _ = grid_mesh(ref, np.ones(u.shape, bool), 3.0, wrap=False)
    V = vertices.copy()
    pushed = np.array([5 * 12 + 5, 7 * 12 + 3])
    V[pushed] += [[1.6, 1.3, 0.4], [-1.4, 0.2, -0.3]]  # past the next row: their triangles flip
    return vertices, faces, V, pushed


def _flipped(V, ref, faces):
    return (face_normals(V, faces) * face_normals(ref, faces)).sum(1) < 0


def test_unfold_turns_every_triangle_back_and_moves_only_the_offenders():
    ref, faces, V, pushed = _creased_grid()
    assert _flipped(V, ref, faces).sum() >= 4
    out, moved = unfold_triangles(V, ref, faces, 0.1, 300, 0.25, 2.0)
    assert not _flipped(out, ref, faces).any()
    # only corners of the offending triangles move (all within two cells of a pushed vertex); the rest
    # of the surface is untouched, bit for bit
    assert moved[pushed].all()
    assert np.array_equal(out[~moved], V[~moved])
    near = np.linalg.norm(ref[:, None, :2] - ref[pushed][None, :, :2], axis=2).min(1) <= 2 * np.sqrt(2) + 1e-9
    assert not (moved & ~near).any()
    # and by no more than the fold: each pushed vertex stays near where the scan put it
    assert np.linalg.norm(out[pushed] - V[pushed], axis=1).max() < 2.5


def test_unfold_keeps_fixed_vertices_and_is_a_no_op_on_a_clean_mesh():
    ref, faces, V, pushed = _creased_grid()
    out, moved = unfold_triangles(V, ref, faces, 0.1, 300, 0.25, 2.0, fixed=pushed[:1])
    assert np.array_equal(out[pushed[0]], V[pushed[0]]) and not moved[pushed[0]]
    assert not _flipped(out, ref, faces).any()
    same, none = unfold_triangles(ref + [3.0, -1.0, 2.0], ref, faces, 0.1, 300, 0.25, 2.0)
    assert not none.any() and np.array_equal(same, ref + [3.0, -1.0, 2.0])


def test_unfold_moves_a_corner_at_most_its_reach_even_where_fixed_corners_keep_folds():
    """Many fixed corners among scattered folds (given points in a crease): some folds cannot be undone,
    and the least-norm steps of the triangles around them conflict. Unbounded, free corners were pushed
    off (530 mm on a structured-light fit); each now stays within reach_edges of its mean edge length,
    and the pass with the fewest flipped triangles is returned."""
    u, v = np.meshgrid(np.arange(12.0), np.arange(12.0), indexing="ij")
    ref = np.stack([u, v, 0.2 * np.sin(u / 3.0)], -1)
    ref, faces, _, _ = grid_mesh(ref, np.ones(u.shape, bool), 3.0, wrap=False)
    rng = np.random.default_rng(197)  # unbounded, this one sends a corner 36.6 mm off
    V = ref + rng.normal(0.0, 0.5, ref.shape) * [1.0, 1.0, 0.3]
    fixed = rng.choice(len(V), 40, replace=False)
    before = _flipped(V, ref, faces).sum()
    out, moved = unfold_triangles(V, ref, faces, 0.1, 300, step_edges=0.25, reach_edges=2.0, fixed=fixed)
    longest_edge = np.sqrt(2.0)  # the grid's diagonals: every vertex's mean edge is shorter
    assert np.linalg.norm(out - V, axis=1).max() <= 2.0 * longest_edge
    assert np.array_equal(out[fixed], V[fixed])
    after = _flipped(out, ref, faces).sum()
    assert after <= before // 5  # most folds are still undone


def test_folds_pinned_by_fixed_corners_are_undone_when_they_may_slide_a_fraction_of_an_edge():
    """The fit's escalation for given points: where folds remain between fixed corners, a second call
    lets the fixed corners slide at most fixed_reach_edges of their mean edge, and every fold goes."""
    u, v = np.meshgrid(np.arange(12.0), np.arange(12.0), indexing="ij")
    ref = np.stack([u, v, 0.2 * np.sin(u / 3.0)], -1)
    ref, faces, _, _ = grid_mesh(ref, np.ones(u.shape, bool), 3.0, wrap=False)
    rng = np.random.default_rng(197)
    V = ref + rng.normal(0.0, 0.5, ref.shape) * [1.0, 1.0, 0.3]
    fixed = rng.choice(len(V), 40, replace=False)
    pinned, _ = unfold_triangles(V, ref, faces, 0.1, 300, 0.25, 2.0, fixed=fixed)
    assert _flipped(pinned, ref, faces).sum() > 0  # the fixed corners hold some folds
    out, moved = unfold_triangles(pinned, ref, faces, 0.1, 300, 0.25, 2.0, fixed=fixed, fixed_reach_edges=0.25)
    assert not _flipped(out, ref, faces).any()
    slid = np.linalg.norm(out[fixed] - pinned[fixed], axis=1)
    assert 0 < slid.max() <= 0.25 * np.sqrt(2.0) + 1e-9
    assert np.array_equal(out[~moved], pinned[~moved])
