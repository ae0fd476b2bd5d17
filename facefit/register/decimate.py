"""Scans of millions of vertices: fit on a decimated copy, take the closest points and texture
coordinates from the full-resolution surface.

A current scanner's 1-5 million vertices buy nothing in the cleanup, the rigid pose search or the shape
prior's closest points (they sample a few thousand points, and a 1 mm surface is as good as a 0.25 mm
one to them), but every one of those steps costs in proportion to the vertex count. So a scan above
[scan_resolution] max_vertices is decimated by vertex clustering (a uniform grid, one vertex per
occupied cell at the mean of its vertices: vectorised numpy, ~0.5 s for 2.5M vertices, where
fast-simplification's quadric decimation alone takes 20-30 s on 5M triangles), optionally smoothed
by fast-simplification from there, and fitted as any scan. Then each bound vertex of the fit moves to
its closest point on the full-resolution surface and takes that point's texture coordinates: the
closest points are searched among the full-resolution triangles of the grid cells around the fit's
vertices only (a crop of a few hundred thousand triangles instead of millions), so the ray-casting
scene is built on that crop.

The grid (CellGrid) is the one index of both steps: the cells of the clustering are the cells of the crop.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import FacefitError
from ..mesh import Mesh, apply_transform, face_normals, procrustes, sampled_median_edge


@dataclass(frozen=True)
class CellGrid:
    """A uniform grid over points (n, 3): origin (3,) float, cell (mm), dims (3,) int64 cells per axis,
    order (n,) int64 the point indices sorted by cell key, sorted_keys (n,) int64 their keys."""

    origin: np.ndarray
    cell: float
    dims: np.ndarray
    order: np.ndarray
    sorted_keys: np.ndarray

    @classmethod
    def build(cls, points: np.ndarray, cell: float) -> "CellGrid":
        """The grid of cell size `cell` (mm) over points (n, 3)."""
        origin = points.min(0) - cell  # one empty cell around: the neighbour cells of a query stay in range
        dims = np.floor((points.max(0) - origin) / cell).astype(np.int64) + 2
        keys = cls._keys(np.floor((points - origin) / cell).astype(np.int64), dims)
        order = np.argsort(keys, kind="stable")  # radix sort of int64 keys: 10x np.unique's hashing
        return cls(origin, float(cell), dims, order, keys[order])

    @staticmethod
    def _keys(cells: np.ndarray, dims: np.ndarray) -> np.ndarray:
        return (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]

    def labels(self) -> tuple[np.ndarray, int]:
        """((n,) int64 the occupied-cell number of every point, number of occupied cells)."""
        ks = self.sorted_keys
        step = np.empty(len(ks), np.int64)
        step[0] = 0
        np.not_equal(ks[1:], ks[:-1], out=step[1:], casting="unsafe")
        label = np.empty(len(ks), np.int64)
        label[self.order] = np.cumsum(step)
        return label, int(label.max(initial=-1)) + 1

    def points_near(self, query: np.ndarray, reach: float) -> np.ndarray:
        """(k,) int64 indices of the grid's points in the cells that the boxes query (q, 3) +- reach (mm) touch."""
        q = np.asarray(query, np.float64)
        lo = np.floor((q - reach - self.origin) / self.cell).astype(np.int64)
        hi = np.floor((q + reach - self.origin) / self.cell).astype(np.int64)
        r = np.arange(int(np.ceil(2.0 * reach / self.cell)) + 1)
        offsets = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
        cells = lo[:, None, :] + offsets[None]
        within = (cells <= hi[:, None, :]).all(2)
        cells = cells[within]
        inside = ((cells >= 0) & (cells < self.dims)).all(1)
        keys = np.unique(self._keys(cells[inside], self.dims))
        lo = np.searchsorted(self.sorted_keys, keys, "left")
        hi = np.searchsorted(self.sorted_keys, keys, "right")
        n = hi - lo
        n_total = int(n.sum())
        if n_total == 0:
            return np.zeros(0, np.int64)
        # the ranges [lo, hi) laid end to end, without a Python loop
        starts = np.repeat(lo - np.concatenate([[0], np.cumsum(n)[:-1]]), n)
        return self.order[starts + np.arange(n_total)]


def cluster_decimate(vertices: np.ndarray, faces: np.ndarray, cell: float, uv: np.ndarray | None = None,
                     colors: np.ndarray | None = None) -> tuple[Mesh, CellGrid]:
    """Vertex clustering (Rossignac-Borrel) of a mesh (vertices (n, 3), faces (m, 3)) on a grid of
    `cell` mm: one vertex per occupied cell at the mean of its vertices (and of their uv (n, 2) and
    colours (n, 3)); triangles keep their winding, those with two corners in one cell and repeated ones
    are dropped. Returns (the decimated Mesh, the grid)."""
    from ..cleanup import unique_rows

    grid = CellGrid.build(vertices, cell)
    label, k = grid.labels()
    count = np.bincount(label, minlength=k).astype(np.float64)

    def mean(a):
        return None if a is None else np.stack([np.bincount(label, a[:, j], k) for j in range(a.shape[1])], 1) / count[:, None]

    G = label[faces]
    G = G[(G[:, 0] != G[:, 1]) & (G[:, 1] != G[:, 2]) & (G[:, 2] != G[:, 0])]
    first, _ = unique_rows(np.sort(G, axis=1))
    return Mesh(mean(vertices), G[np.sort(first)], uv=mean(uv), vertex_colors=mean(colors)), grid


def quadric_decimate(mesh: Mesh, target_vertices: int) -> Mesh:
    """fast-simplification (quadric error) of mesh down to about target_vertices; uv and colours of
    each new vertex are those of the input's nearest vertex (the copy's uv only serves vertices the
    full-resolution step does not reach)."""
    import fast_simplification
    from scipy.spatial import cKDTree

    v, f = fast_simplification.simplify(mesh.vertices.astype(np.float32), mesh.faces.astype(np.int32),
                                        target_count=2 * target_vertices)
    v = v.astype(np.float64)
    near = None
    if mesh.uv is not None or mesh.vertex_colors is not None:
        near = cKDTree(mesh.vertices).query(v)[1]
    return Mesh(v, f, uv=None if mesh.uv is None else mesh.uv[near],
                vertex_colors=None if mesh.vertex_colors is None else mesh.vertex_colors[near])


@dataclass(frozen=True)
class DecimatedScan:
    """mesh: the copy the fit runs on (its texture the scan's); full: the scan; grid: the clustering's
    grid over full's vertices; cell (mm); seconds."""

    mesh: Mesh
    full: Mesh
    grid: CellGrid
    cell: float
    seconds: float


def decimate_scan(scan: Mesh, target_vertices: int, quadric: bool = False) -> DecimatedScan:
    """A copy of scan (a mesh) with about target_vertices vertices: the grid cell is the scan's sample
    spacing times sqrt(vertices / target_vertices) (a surface's vertex count goes with 1 / cell^2)."""
    t0 = time.perf_counter()
    if scan.is_point_cloud:
        raise FacefitError("decimate_scan takes a triangle mesh: a point cloud is fitted as it is")
    edge = sampled_median_edge(scan.vertices, scan.faces)
    cell = edge * np.sqrt(scan.n_vertices / float(target_vertices))
    copy, grid = cluster_decimate(scan.vertices, scan.faces, cell, scan.uv, scan.vertex_colors)
    if quadric and copy.n_vertices > target_vertices:
        copy = quadric_decimate(copy, target_vertices)
    copy.texture = scan.texture
    return DecimatedScan(copy, scan, grid, float(cell), time.perf_counter() - t0)


def full_resolution_closest(full: Mesh, grid: CellGrid, points: np.ndarray, reach: float) -> dict:
    """Closest points of points (q, 3) on the full-resolution mesh within reach (mm), searched among
    the triangles with a vertex in the grid cells the boxes points +- reach touch (a crop: a point whose
    closest point is further than reach may get a wrong one, and is marked not within reach). Returns
    dict(point (q, 3), distance (q,), within (q,) bool, uv (q, 2) or None, crop_faces: triangles searched)."""
    import open3d as o3d

    near = grid.points_near(points, reach)
    in_crop = np.zeros(full.n_vertices, bool)
    in_crop[near] = True
    crop = full.faces[in_crop[full.faces].any(1)]
    if len(crop) == 0:
        nan = np.full((len(points), 3), np.nan)
        return {"point": nan, "distance": np.full(len(points), np.inf), "within": np.zeros(len(points), bool),
                "uv": None, "crop_faces": 0}
    scene = o3d.t.geometry.RaycastingScene()  # all vertices, the crop's triangles: the BVH is over triangles
    scene.add_triangles(full.vertices.astype(np.float32), crop.astype(np.uint32))
    ans = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))
    tri = crop[ans["primitive_ids"].numpy().astype(np.int64)]
    buv = ans["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1 - buv[:, 0] - buv[:, 1], buv[:, 0], buv[:, 1]], 1)
    p = np.einsum("ij,ijk->ik", bary, full.vertices[tri])  # float64 from the barycentrics
    uv = None if full.uv is None else np.einsum("ij,ijk->ik", bary, full.uv[tri])
    d = np.linalg.norm(p - points, axis=1)
    return {"point": p, "distance": d, "within": d <= reach, "uv": uv, "crop_faces": len(crop)}


def needs_decimation(scan: Mesh, cfg: dict) -> bool:
    """A mesh scan with more than [scan_resolution] max_vertices vertices."""
    sr = cfg.get("scan_resolution")
    return bool(sr) and not scan.is_point_cloud and scan.n_vertices > int(sr["max_vertices"])


def fit_decimated(scan: Mesh, landmarks: dict | None, cfg: dict, method: str, head, initial_similarity, fit):
    """fit (register.fit.fit_scan) on the decimated copy of scan, then each bound vertex (not a given
    point's) moved to its closest point on the full-resolution surface, taking its texture
    coordinates; the landmarks, head-frame vertices and fold-over count follow. A vertex whose
    full-resolution closest point is further than reach_cells x cell keeps its place on the copy
    (the copy was cleaned, the full scan was not: what is that far is junk the cleanup removed). Returns the FitResult, report["scan_resolution"] saying what
    was done."""
    from ..config import section
    from ..generic import load_generic_head
    from .decimate_config import ScanResolutionConfig
    from .features import model_points
    from .fit import count_foldovers

    sc = section(cfg, "scan_resolution", ScanResolutionConfig)
    if sc.target_vertices >= sc.max_vertices:
        raise FacefitError(f"[scan_resolution] target_vertices ({sc.target_vertices}) must be below max_vertices "
                           f"({sc.max_vertices}): lower it")
    head = head or load_generic_head()
    dec = decimate_scan(scan, sc.target_vertices, sc.quadric)
    inner = {**cfg, "scan_resolution": {**cfg["scan_resolution"], "max_vertices": 2 ** 62}}  # no recursion
    res = fit(dec.mesh, landmarks, inner, method=method, head=head, initial_similarity=initial_similarity)

    t0 = time.perf_counter()
    movable = res.bound.copy()
    pts = model_points(head)
    for name in res.report.get("landmarks_used") or []:  # given points stay where the user put them
        if name in pts:
            movable[pts[name]] = False
    idx = np.flatnonzero(movable)
    c = full_resolution_closest(dec.full, dec.grid, res.vertices[idx], sc.reach_cells * dec.cell)
    take = c["within"]
    moved = np.zeros(len(res.vertices), bool)
    moved[idx[take]] = True
    V = res.vertices.copy()
    V[idx[take]] = c["point"][take]
    uv = res.uv.copy()
    if c["uv"] is not None:
        uv[idx[take]] = c["uv"][take]
    # the generic head's normals after its best rotation onto the fit: fold-overs as the fit counts them
    head_n = face_normals(head.vertices, head.faces)
    ref_n = head_n @ procrustes(res.vertices, head.vertices)[:3, :3]
    reverted = np.zeros(len(V), bool)
    for _ in range(8):
        # a sub-mm move onto the dense surface can turn a small triangle in a crease (eyelid, nostril):
        # its corners go back to their place on the copy, which had no fold-overs of its own
        flipped = (face_normals(V, head.faces) * ref_n).sum(1) < 0
        back = np.zeros(len(V), bool)
        back[head.faces[flipped].ravel()] = True
        back &= moved & ~reverted
        if not back.any():
            break
        V[back], uv[back], reverted[back] = res.vertices[back], res.uv[back], True
    take[np.isin(idx, np.flatnonzero(reverted))] = False
    shift = c["distance"][take]
    H = procrustes(V, head.vertices)
    folds = count_foldovers(V, head.faces, head_n @ H[:3, :3])
    lm = head.points("landmarks")
    res.vertices, res.uv, res.head_frame_vertices = V, uv, apply_transform(H, V)
    res.landmarks = {n: V[i].copy() for n, i in lm.items()}
    rep = res.report
    rep["scan_resolution"] = {
        "full_vertices": scan.n_vertices, "full_faces": len(scan.faces), "fitted_vertices": dec.mesh.n_vertices,
        "fitted_faces": len(dec.mesh.faces), "cell_mm": round(dec.cell, 4), "quadric": sc.quadric,
        "moved_to_full_resolution": int(take.sum()), "not_within_reach": int((~c["within"]).sum()),
        "kept_on_copy_against_foldovers": int(reverted.sum()),
        "shift_mm": {"mean": round(float(shift.mean()), 4) if len(shift) else 0.0,
                     "max": round(float(shift.max()), 4) if len(shift) else 0.0},
        "crop_faces": c["crop_faces"], "foldovers_on_copy": rep.get("foldovers")}
    rep["scan_vertices"], rep["scan_faces"] = scan.n_vertices, len(scan.faces)
    rep["foldovers"] = folds
    secs = rep.setdefault("seconds", {})
    secs["decimate"] = round(dec.seconds, 4)
    secs["full_resolution"] = round(time.perf_counter() - t0, 4)
    secs["total"] = round(secs.get("total", 0.0) + dec.seconds + secs["full_resolution"], 4)
    return res


def subdivide_midpoint(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None = None,
                       times: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Midpoint subdivision, `times` rounds: each triangle of faces (m, 3) into 4, a new vertex at the
    middle of each edge of vertices (n, 3), its uv (n, 2) the mean of the edge's (a seam's edges are
    split on each side, as the scan's own vertices are). Returns (vertices, faces, uv): 4^times x the
    triangles. Makes a dense scan of a real one (benchmarks, tests of the decimation)."""
    V, F, T = np.asarray(vertices, np.float64), np.asarray(faces, np.int64), uv
    for _ in range(times):
        n, m = len(V), len(F)
        e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        key = e[:, 0] * n + e[:, 1]
        order = np.argsort(key, kind="stable")
        ks = key[order]
        new = np.ones(len(ks), bool)
        new[1:] = ks[1:] != ks[:-1]
        edge_id = np.empty(len(ks), np.int64)
        edge_id[order] = np.cumsum(new) - 1
        a, b = ks[new] // n, ks[new] % n
        V = np.concatenate([V, (V[a] + V[b]) / 2])
        T = None if T is None else np.concatenate([T, (T[a] + T[b]) / 2])
        m01, m12, m20 = (edge_id.reshape(3, m) + n)
        f0, f1, f2 = F.T
        F = np.concatenate([np.stack(s, 1) for s in ((f0, m01, m20), (m01, f1, m12), (m20, m12, f2), (m01, m12, m20))])
    return V, F, T
