"""Local deformation (registration step 5) and the regularised non-rigid refinement.

Each generic-head vertex moves to the closest point of the scan surface (Open3D RaycastingScene
compute_closest_points) and takes that point's texture coordinates (barycentric interpolation of the
scan's per-vertex uv). A vertex whose closest point lies on a triangle touching the scan's border (a
hole), is too far, or whose normal disagrees with the surface's stays UNBOUND: its displacement is the
harmonic interpolation of its bound neighbours' displacements (one sparse solve), so nothing spikes
into holes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg  # noqa: F401  (sp.linalg)

from ..errors import FacefitError
from ..mesh import (
    Mesh,
    boundary_vertex_mask,
    face_normals,
    grow_rings,
    orient_normals_outward,
    sampled_median_edge,
    smoothed_face_normals,
    vertex_adjacency,
    vertex_normals,
    winding_points_outward,
)
from ..threads import Pending, in_thread
from .config import LocalConfig, NonrigidConfig, SurfaceConfig


@dataclass
class ScanSurface:
    """A scan prepared for closest-point queries.

    mesh: the scan (mm). border_face (m,) bool: triangles with a vertex on a boundary (hole/edge).
    face_normal (m, 3) outward unit normals. For a point cloud the closest point is the nearest vertex,
    vertex_normal (n, 3) its outward normal and spacing (n,) its sample spacing.
    """

    mesh: Mesh
    rim_spacings: float  # a closest point this many spacings aside (in the surface's tangent plane) is beyond a rim
    scene: object = None
    tree: object = None
    border_face: np.ndarray | None = None
    face_normal: np.ndarray | None = None
    vertex_normal: np.ndarray | None = None
    # sample spacing: a mesh's median edge (float), a cloud's mean distance from each point to its 4 nearest (n,)
    spacing: np.ndarray | float = 1.0
    outward: bool | None = None  # the mesh's own face orientation points outward
    _vertex_tree: object = None

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo (3,), hi (3,)) of the scan's vertices: the surface lies inside."""
        return self.mesh.vertices.min(0), self.mesh.vertices.max(0)

    def vertex_tree(self):
        """A scipy cKDTree over the scan's vertices (made once: the hair's roughness and the noise use it;
        a mesh surface starts making it in a thread when it is built)."""
        if self.tree is not None:
            return self.tree
        if self._vertex_tree is None:
            self._vertex_tree = _kd_tree(self.mesh.vertices)
        if isinstance(self._vertex_tree, Pending):
            self._vertex_tree = self._vertex_tree.result()
        return self._vertex_tree

    @classmethod
    def build(cls, mesh: Mesh, cfg: SurfaceConfig | None = None,
              winding_faces: np.ndarray | None = None) -> "ScanSurface":
        """cfg: the [register.surface] section (rim_spacings, normal_scale_mm; None: the configuration's).
        winding_faces (m,) bool: the faces whose winding decides which way is out (default all; the
        large pieces: a small piece of junk wound the other way on the convex hull can outvote a face)."""
        if cfg is None:
            from ..config import load_config, section

            cfg = section(load_config(), "register.surface", SurfaceConfig)
        rim_spacings, normal_scale_mm = float(cfg.rim_spacings), float(cfg.normal_scale_mm)
        if mesh.is_point_cloud:
            import open3d as o3d
            from scipy.spatial import cKDTree

            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(mesh.vertices))
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
            vn = orient_normals_outward(mesh.vertices, np.asarray(pc.normals))
            tree = cKDTree(mesh.vertices)
            d, _ = tree.query(mesh.vertices, 5)
            return cls(mesh, rim_spacings, tree=tree, vertex_normal=vn, spacing=d[:, 1:].mean(1))
        import open3d as o3d

        # the boundary's sorts and the KD-tree run outside the GIL: beside the normals, in threads
        border = in_thread(_border_faces, mesh.n_vertices, mesh.faces)
        tree = in_thread(_kd_tree, mesh.vertices)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32))
        edge = sampled_median_edge(mesh.vertices, mesh.faces)
        outward = winding_points_outward(mesh.vertices, mesh.faces if winding_faces is None else mesh.faces[winding_faces])
        surface = cls(mesh, rim_spacings, scene=scene, outward=outward, spacing=edge, _vertex_tree=tree)
        surface.face_normal = surface.outward_face_normals(normal_scale_mm)
        surface.border_face = border.result()
        return surface

    def outward_face_normals(self, scale_mm: float) -> np.ndarray:
        """(m, 3) a mesh scan's outward unit face normals averaged over about scale_mm of surface
        (mesh.smoothed_face_normals)."""
        fn = smoothed_face_normals(self.mesh.vertices, self.mesh.faces, scale_mm, edge_mm=self.spacing)
        return fn if self.outward else -fn

    def closest(self, points: np.ndarray) -> dict:
        """Closest scan points of points (n, 3): dict(point (n, 3), distance (n,), normal (n, 3),
        border (n,) bool, uv (n, 2) or None)."""
        m = self.mesh
        if self.scene is None:
            d, j = self.tree.query(points)
            # as a mesh's border triangles: a point whose nearest sample lies beside it, not below it, is
            # beyond the cloud's rim or over a hole (on a frontal scan the model's cheeks and temples
            # would otherwise all bind to its edge)
            n = self.vertex_normal[j]
            beside = tangential_offset(points - m.vertices[j], n) > self.rim_spacings * self.spacing[j]
            return {"point": m.vertices[j], "distance": d, "normal": n, "border": beside,
                    "uv": None if m.uv is None else m.uv[j]}
        import open3d as o3d

        ans = self.scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
        fid = ans["primitive_ids"].numpy().astype(np.int64)
        buv = ans["primitive_uvs"].numpy().astype(np.float64)
        bary = np.stack([1 - buv[:, 0] - buv[:, 1], buv[:, 0], buv[:, 1]], 1)
        tri = m.faces[fid]
        # recompute the point in float64 from the barycentrics (the scene works in float32)
        p = np.einsum("ij,ijk->ik", bary, m.vertices[tri])
        uv = None if m.uv is None else np.einsum("ij,ijk->ik", bary, m.uv[tri])
        # on a border triangle, a point right above it binds; one beside the rim (or a hole's) does not
        n = self.face_normal[fid]
        border = self.border_face[fid] & (tangential_offset(points - p, n) > self.rim_spacings * self.spacing)
        return {"point": p, "distance": np.linalg.norm(p - points, axis=1), "normal": n, "border": border, "uv": uv}


def tangential_offset(offsets: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(n,) length of offsets (n, 3) within the planes of unit normals (n, 3): how far a point lies beside
    its closest surface point rather than above it."""
    return np.linalg.norm(offsets - np.einsum("ij,ij->i", offsets, normals)[:, None] * normals, axis=1)


def _border_faces(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """(m,) bool: the faces with a vertex on the mesh's boundary."""
    return boundary_vertex_mask(n_vertices, faces)[faces].any(1)


def _kd_tree(points: np.ndarray):
    from scipy.spatial import cKDTree

    return cKDTree(points)


def bind_vertices(surface: ScanSurface, vertices: np.ndarray, normals: np.ndarray, max_distance: float,
                  max_normal_deg: float) -> dict:
    """Closest points of vertices (n, 3) with unit normals (n, 3) and which of them bind.

    Returns the closest() dict plus bound (n,) bool: not on a border triangle, within max_distance mm,
    surface normal within max_normal_deg of the vertex normal."""
    c = surface.closest(vertices)
    agree = (c["normal"] * normals).sum(1) > np.cos(np.radians(max_normal_deg))
    c["bound"] = (~c["border"]) & (c["distance"] <= max_distance) & agree
    return c


def harmonic_fill(n_vertices: int, faces: np.ndarray, values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """values (n, k) with the rows where known (n,) bool is False replaced by the harmonic
    interpolation (uniform Laplacian, one sparse solve) of the known rows. Unknown rows in a
    component with no known row get zeros."""
    from ..mesh import uniform_laplacian

    values = np.asarray(values, np.float64)
    out = values.copy()
    unk = ~np.asarray(known, bool)
    if not unk.any():
        return out
    if not (~unk).any():
        out[:] = 0.0
        return out
    L = uniform_laplacian(n_vertices, faces).tocsr()
    Luu = L[unk][:, unk]
    Luk = L[unk][:, ~unk]
    rhs = -(Luk @ values[~unk])
    # a tiny diagonal keeps components without known rows solvable (they go to zero)
    x = sp.linalg.spsolve((Luu + 1e-8 * sp.identity(Luu.shape[0])).tocsc(), rhs)
    out[unk] = x.reshape(-1, values.shape[1])
    return out


def local_deform(vertices: np.ndarray, faces: np.ndarray, surface: ScanSurface, cfg: LocalConfig,
                 bind_normal_deg: float, smooth_unbound: bool = True, reference_normals: np.ndarray | None = None,
                 anchors: dict[int, np.ndarray] | None = None, exclude: np.ndarray | None = None) -> dict:
    """Move every vertex (n, 3) to its closest scan point where it binds (within cfg.bind_max_mm, normals
    within bind_normal_deg; paper section 4).

    Unbound vertices get the harmonic interpolation of the bound displacements (smooth_unbound) or keep
    their position. Triangles whose normal turns against reference_normals (m, 3) (default: the input
    shape's) unbind their corners, for a few passes: no fold-overs. anchors {vertex: (3,) position}
    (the user's given points) are pinned: those vertices end exactly there and are never unbound.
    exclude (n,) bool: vertices that never bind (hair over the scalp, clothing: hair_vertices).
    Returns dict(vertices (n, 3), uv (n, 2) (NaN where unbound or no scan uv), bound (n,),
    distance (n,) from the input position to its closest scan point)."""
    vn = vertex_normals(vertices, faces)
    c = bind_vertices(surface, vertices, vn, cfg.bind_max_mm, bind_normal_deg)
    bound = c["bound"].copy()
    if exclude is not None:
        bound &= ~np.asarray(exclude, bool)
    target = c["point"].copy()
    pinned = np.zeros(len(vertices), bool)
    if anchors:
        a_idx = np.fromiter(anchors, np.int64, len(anchors))
        # a given point is the user's: the vertex goes there, not to the closest point of its neighbourhood
        target[a_idx] = np.array([anchors[i] for i in a_idx]).reshape(-1, 3)
        pinned[a_idx] = True
    ref = face_normals(vertices, faces) if reference_normals is None else reference_normals
    for _ in range(cfg.foldover_passes + 1):
        known = bound | pinned
        disp = np.where(known[:, None], target - vertices, 0.0)
        if smooth_unbound:
            disp = harmonic_fill(len(vertices), faces, disp, known)
        # dense small triangles projected onto a coarser scan can flip: unbind their corners, refill
        flipped = (face_normals(vertices + disp, faces) * ref).sum(1) < 0
        if not flipped.any() or not smooth_unbound:
            break
        bound[faces[flipped].ravel()] = False
    uv = np.full((len(vertices), 2), np.nan)
    if c["uv"] is not None:
        uv[bound] = c["uv"][bound]
        if pinned.any():  # a pinned vertex takes the texture coordinates under its given point
            cp = surface.closest(target[pinned])
            if cp["uv"] is not None:
                uv[pinned] = cp["uv"]
    return {"vertices": vertices + disp, "uv": uv, "bound": bound | pinned, "distance": c["distance"]}


def hair_vertices(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, bound: np.ndarray, image: np.ndarray,
                  texture_cfg, head) -> tuple[np.ndarray, dict]:
    """(n,) bool: the bound vertices of a fit (vertices (n, 3), faces (m, 3), uv (n, 2) scan uv, NaN where
    unbound, bound (n,) bool) that lie on hair or clothing in the scan's colour image (h, w, 3) uint8,
    and the test's report. The texture stage's own cap and hair test (texture.binding.bind_to_image,
    texture_cfg its [texture] section): colours off the forehead's skin statistics, only over the
    scalp (above the brows, the temples, over the ears) and the neck below the chin (a collar); brows,
    stubble and lips in front stay. Hair stands off the skull: a fit that binds to it grows the
    skull to the hair's shape, and one that does not keeps the prior's skull there. The one colour
    hair test: [register.local] hair_from_colour (local_fit) and hair.find_hair's colour part call it."""
    from ..texture.binding import bind_to_image

    b = bind_to_image(vertices, faces, uv, bound, image, texture_cfg, head=head)
    return b.removed, {"unbound": int(b.removed.sum()), "forehead_sample": b.report["forehead"]["sample"]}


def nonrigid_refine(vertices: np.ndarray, faces: np.ndarray, surface: ScanSurface, cfg: NonrigidConfig,
                    bind_normal_deg: float, anchors: dict[int, np.ndarray] | None = None,
                    reference_normals: np.ndarray | None = None, scan_samples=None) -> tuple[np.ndarray, dict]:
    """Regularised non-rigid fit (beyond the paper): a few rounds of closest-point correspondences,
    each solved for the vertices (n, 3) minimising  sum_bound |v_i - c_i|^2 + alpha |L (V - V0)|^2
    (+ anchor weight * |v_a - target_a|^2 for given feature points), alpha decreasing.

    V0 is the input shape (the RBF warp), so the generic head's detail is kept where the scan has none.
    Corners of triangles that flip against reference_normals (m, 3) (default V0's) lose their data term.
    scan_samples (a rigid.PointSet of scan points with normals) adds scan -> model correspondences.
    Returns (vertices (n, 3), report dict)."""
    from ..mesh import uniform_laplacian

    n = len(vertices)
    V0 = np.asarray(vertices, np.float64)
    L = uniform_laplacian(n, faces).tocsr()
    LtL = (L.T @ L).tocsr()
    LtLV0 = LtL @ V0
    anchors = anchors or {}
    a_idx = np.array(list(anchors), np.int64)
    a_pos = np.array([anchors[i] for i in a_idx]).reshape(-1, 3)
    V = V0.copy()
    adj = vertex_adjacency(n, faces)
    ref = face_normals(V0, faces) if reference_normals is None else reference_normals
    frozen = np.zeros(n, bool)  # corners of triangles that flipped: no data term from then on
    wa = np.zeros(n)
    if len(a_idx):
        np.add.at(wa, a_idx, cfg.anchor_weight)
    rounds = []
    for alpha, dmax in zip(cfg.alphas, cfg.max_mm):
        for _ in range(cfg.inner):
            vn = vertex_normals(V, faces)
            c = bind_vertices(surface, V, vn, dmax, bind_normal_deg)
            w = (c["bound"] & ~frozen).astype(np.float64)
            rhs = w[:, None] * c["point"] + alpha * LtLV0
            if scan_samples is not None and cfg.symmetric_weight > 0:
                # scan -> model pairs too: pulls the model onto scan features it would slide past
                from scipy.spatial import cKDTree

                d, i = cKDTree(V).query(scan_samples.points)
                ok = (d < dmax) & ((vn[i] * scan_samples.normals).sum(1) > np.cos(np.radians(bind_normal_deg)))
                ok &= ~frozen[i]
                ws = cfg.symmetric_weight * len(V) / max(len(scan_samples.points), 1)
                w = w + np.bincount(i[ok], minlength=n) * ws
                for k in range(3):
                    rhs[:, k] += np.bincount(i[ok], weights=scan_samples.points[ok, k], minlength=n) * ws
            if len(a_idx):
                rhs[a_idx] += cfg.anchor_weight * a_pos
            A = (sp.diags(w + wa) + alpha * LtL).tocsr()
            # SPD system, warm-started from the previous shape: a few CG steps per coordinate suffice
            V = np.stack([sp.linalg.cg(A, rhs[:, k], x0=V[:, k], rtol=1e-7, maxiter=cfg.cg_iterations)[0]
                          for k in range(3)], 1)
            flipped = (face_normals(V, faces) * ref).sum(1) < 0
            if flipped.any():
                hit = np.zeros(n, bool)
                hit[faces[flipped].ravel()] = True
                frozen |= grow_rings(hit, adj, cfg.freeze_rings)  # and their neighbours: a fold is pulled from around it
        rounds.append({"alpha": alpha, "bound": int(c["bound"].sum()), "frozen": int(frozen.sum()),
                       "mean_mm": float(c["distance"][c["bound"]].mean()) if c["bound"].any() else None})
    if not np.isfinite(V).all():
        raise FacefitError("non-rigid refinement diverged (NaN): check the scan for degenerate geometry")
    return V, {"rounds": rounds}


def repair_foldovers(vertices: np.ndarray, reference: np.ndarray, faces: np.ndarray, rings: int,
                     passes: int, fixed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Unfold flipped triangles: where a triangle of vertices (n, 3) points against the same triangle
    of reference (n, 3) (the generic head after the similarity), its corners and `rings` rings around
    them take the harmonic interpolation of the surrounding displacement (vertices - reference); a fold
    still there after k such fills gets (k + 1) x rings rings, the folds already undone keep their patch.

    fixed (k,) int: vertices that keep their position (given points). A pass that does not lower the
    count of flipped triangles ends the repair: the folds left (held by given points or the scan's own
    creases) go to unfold_triangles, which moves only their corners. Growing the patch further to undo
    them unbinds it all: on a 1.3 mm decimated scan with 8 given points, 2 flipped triangles at the
    lips grew a patch over the whole mouth and chin (1123 vertices unbound).
    Returns (repaired vertices (n, 3), touched (n,) bool: the vertices that were re-interpolated)."""
    ref_n = face_normals(reference, faces)
    adj = vertex_adjacency(len(vertices), faces)
    V = np.asarray(vertices, np.float64).copy()
    touched = np.zeros(len(V), bool)
    best = (V.copy(), touched.copy())
    last = None
    for k in range(passes):
        flipped = (face_normals(V, faces) * ref_n).sum(1) < 0
        if last is not None and flipped.sum() >= last:
            return best
        last = int(flipped.sum())
        best = (V.copy(), touched.copy())
        if not flipped.any():
            break
        hit = np.zeros(len(V), bool)
        hit[faces[flipped].ravel()] = True
        # a fold still there after k fills may need a wider patch (a gentler displacement gradient): only its
        # patch grows, (k + 1) x rings rings around its corners; growing every earlier patch too re-filled
        # 250-1400 vertices for a dozen lip folds on james with 0.1-0.2 mm of noise
        touched |= grow_rings(hit, adj, (k + 1) * rings)
        if fixed is not None:
            touched[fixed] = False
        V = reference + harmonic_fill(len(V), faces, V - reference, ~touched)
    return V, touched


@dataclass(frozen=True)
class HeldRepair:
    """repair_and_unfold's result: vertices (n, 3); touched (n,) bool the vertices the fold repair
    re-filled; unfolded (n,) bool those the unfolding moved; given_slid_mm how far the fixed (given)
    points slid to undo a fold pinned by them (None: no such fold); released (r,) int the held vertices
    let go because holding them left a fold."""

    vertices: np.ndarray
    touched: np.ndarray
    unfolded: np.ndarray
    given_slid_mm: float | None
    released: np.ndarray


def repair_and_unfold(vertices: np.ndarray, fold_ref: np.ndarray, generic: np.ndarray, faces: np.ndarray,
                      rings: int, passes: int, unfold: dict, given_reach_edges: float,
                      fixed: np.ndarray | None = None, held: dict[int, np.ndarray] | None = None,
                      release_rings: int = 2) -> HeldRepair:
    """The fold repairs of a local fit (vertices (n, 3)): repair_foldovers against fold_ref (n, 3), then
    unfold_triangles against generic (n, 3) brought onto the result by its best similarity (unfold:
    its area_fraction, max_passes, step_edges, reach_edges). fixed (j,) int (given points) keep their
    position, or where a fold remains pinned by them slide at most given_reach_edges.

    held {vertex: (3,) position} (the points pinning the warp) are put back there (the projection may
    have moved them) and kept as the given points are, boundary conditions of the re-fill, wherever that
    does not fold: a held vertex within release_rings rings of a fold left at the end, or of a vertex
    the repair re-filled that the repair holding none of them leaves bound (holding a mouth corner grew
    the lips' patch by 150-200 vertices on james with noise), is released (left where the projection
    put it, re-filled as any vertex) and both repairs are done again from vertices, until no held
    vertex is so."""
    from ..mesh import apply_transform, procrustes

    base = np.empty(0, np.int64) if fixed is None else np.asarray(fixed, np.int64)
    held = held or {}
    h_idx = np.fromiter(held, np.int64, len(held))
    h_pos = np.array([held[i] for i in h_idx], np.float64).reshape(-1, 3)
    released = np.empty(0, np.int64)
    adj = vertex_adjacency(len(vertices), faces) if len(h_idx) else None
    free_touched = None
    if len(h_idx):  # what the repair re-fills holding none of them: a held one must not make it re-fill more
        _, free_touched = repair_foldovers(vertices, fold_ref, faces, rings, passes, fixed=fixed)
    while True:
        kept = ~np.isin(h_idx, released)
        keep = h_idx[kept]
        both = np.union1d(base, keep).astype(np.int64)
        fix = both if len(both) else None
        V0 = np.asarray(vertices, np.float64).copy()
        V0[keep] = h_pos[kept]
        V, touched = repair_foldovers(V0, fold_ref, faces, rings, passes, fixed=fix)
        ref = apply_transform(procrustes(generic, V, scale=True), generic)
        V, unfolded = unfold_triangles(V, ref, faces, fixed=fix, **unfold)
        ref_n = face_normals(ref, faces)
        slid = None
        if fix is not None and ((face_normals(V, faces) * ref_n).sum(1) < 0).any():
            pinned = V[fix]
            V, again = unfold_triangles(V, ref, faces, fixed=fix, fixed_reach_edges=given_reach_edges, **unfold)
            unfolded |= again
            if len(base):  # the given points' slide (a held one may slide as far)
                given = np.isin(fix, base)
                slid = round(float(np.linalg.norm(V[fix[given]] - pinned[given], axis=1).max()), 3)
        folded = (face_normals(V, faces) * ref_n).sum(1) < 0
        extra = np.zeros(len(V), bool) if free_touched is None else touched & ~free_touched
        if not len(keep) or not (folded.any() or extra.any()):
            return HeldRepair(V, touched, unfolded, slid, released)
        near = extra.copy()
        near[faces[folded].ravel()] = True
        near = grow_rings(near, adj, release_rings)
        if not near[keep].any():
            return HeldRepair(V, touched, unfolded, slid, released)
        released = np.union1d(released, keep[near[keep]])


def unfold_triangles(vertices: np.ndarray, reference: np.ndarray, faces: np.ndarray, area_fraction: float,
                     max_passes: int, step_edges: float, reach_edges: float, fixed: np.ndarray | None = None,
                     fixed_reach_edges: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Turn every triangle of vertices (n, 3) that is flipped (or nearly flat) against the same triangle
    of reference (n, 3) (the generic head brought onto the fit) back to the reference's side, moving
    only its corners and only as far as needed.

    A triangle's twice-area along the reference unit normal r, f = r . ((b - a) x (c - a)), is linear
    in each corner: its gradient at a is (b - c) x r, a move in the reference's tangent plane (the
    corner slides along the surface rather than off it). Each pass moves the corners of the triangles
    with f under area_fraction x their reference twice-area by the least-norm step that reaches it
    (a corner shared by several takes their mean) and stops once every triangle has half of it.
    Unlike a harmonic re-fill of a patch, a crease keeps its shape: only the few offending corners move.
    fixed (k,) int: vertices that move at most fixed_reach_edges (0: they keep their position; given
    points, which a caller lets slide a fraction of an edge only where a fold cannot be undone otherwise).
    A corner moves at most step_edges of its mean reference edge length a pass and reach_edges of it in
    all: a sliver's least-norm step is huge (its gradient is one short edge), and conflicting triangles
    around a fixed corner would otherwise push a free corner off across the head.
    Returns (vertices (n, 3), moved (n,) bool)."""
    R = np.asarray(reference, np.float64)
    ref = np.cross(R[faces[:, 1]] - R[faces[:, 0]], R[faces[:, 2]] - R[faces[:, 0]])
    ref_twice_area = np.linalg.norm(ref, axis=1)
    r = ref / np.maximum(ref_twice_area, 1e-300)[:, None]
    target = area_fraction * ref_twice_area
    V0 = np.asarray(vertices, np.float64)
    V = V0.copy()
    n = len(V)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    length = np.linalg.norm(R[edges[:, 0]] - R[edges[:, 1]], axis=1)
    edge_mm = (np.bincount(edges.ravel(), np.repeat(length, 2), n)
               / np.maximum(np.bincount(edges.ravel(), minlength=n), 1))
    free = np.ones(n)
    reach = np.full(n, float(reach_edges))
    if fixed is not None:
        fixed = np.asarray(fixed, np.int64)
        free[fixed] = float(fixed_reach_edges > 0)
        reach[fixed] = fixed_reach_edges
    moved = np.zeros(n, bool)
    best, best_flipped = (V.copy(), moved.copy()), np.inf
    for done in range(max_passes + 1):
        a, b, c = V[faces[:, 0]], V[faces[:, 1]], V[faces[:, 2]]
        f = (np.cross(b - a, c - a) * r).sum(1)
        flipped = int((f < 0).sum())
        if flipped < best_flipped:  # where a fold cannot be undone (a fixed corner far across), the
            best, best_flipped = (V.copy(), moved.copy()), flipped  # pass with the fewest flipped wins
        if not (f < 0.5 * target).any():
            return V, moved
        if done == max_passes:
            return best
        t = np.nonzero(f < target)[0]
        tri = faces[t]
        A, B, C = V[tri[:, 0]], V[tri[:, 1]], V[tri[:, 2]]
        grad = np.stack([np.cross(B - C, r[t]), np.cross(C - A, r[t]), np.cross(A - B, r[t])], 1)  # (k, 3, 3)
        grad *= free[tri][:, :, None]
        step = (target[t] - f[t]) / np.maximum((grad ** 2).sum((1, 2)), 1e-300)
        move = (step[:, None, None] * grad).reshape(-1, 3)
        idx = tri.ravel()
        total = np.stack([np.bincount(idx, move[:, k], n) for k in range(3)], 1)
        count = np.bincount(idx, minlength=n)
        hit = count > 0
        d = _clamp_rows(total[hit] / count[hit, None], step_edges * edge_mm[hit])
        V[hit] = V0[hit] + _clamp_rows(V[hit] + d - V0[hit], reach[hit] * edge_mm[hit])
        moved |= hit & (free > 0)
    return best


def _clamp_rows(x: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """The rows of x (k, 3) shortened to at most limit (k,) long, directions kept."""
    return x * np.minimum(1.0, limit / np.maximum(np.linalg.norm(x, axis=1), 1e-300))[:, None]


def affine_refine(vertices: np.ndarray, faces: np.ndarray, surface: ScanSurface, cfg: NonrigidConfig,
                  bind_normal_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Trimmed affine ICP of vertices (n, 3) onto the scan: head proportions (width, height, depth)
    differ between people more than a uniform scale allows. Returns (vertices (n, 3), 4x4 affine).

    Least squares  sum_bound |A v_i + t - c_i|^2 + lam |A - I|^2 (lam = affine_reg * bound count)."""
    V = np.asarray(vertices, np.float64).copy()
    total = np.eye(4)
    for _ in range(cfg.affine_iterations):
        vn = vertex_normals(V, faces)
        c = bind_vertices(surface, V, vn, cfg.affine_max_mm, bind_normal_deg)
        ok = c["bound"]
        if ok.sum() < cfg.affine_min_bound:
            break
        d = c["distance"][ok]
        ok[np.nonzero(ok)[0][d > np.quantile(d, cfg.affine_trim)]] = False
        mu = V[ok].mean(0)
        P = V[ok] - mu
        Q = c["point"][ok] - mu
        lam = cfg.affine_reg * ok.sum() * float((P * P).sum(1).mean())
        # normal equations for A (3x3) with translation eliminated by centring, ridge towards I
        PtP = P.T @ P - np.outer(P.sum(0), P.sum(0)) / len(P)
        QtP = Q.T @ P - np.outer(Q.sum(0), P.sum(0)) / len(P)
        A = np.linalg.solve(PtP + lam * np.eye(3), (QtP + lam * np.eye(3)).T).T
        t = (Q - P @ A.T).mean(0)
        step = np.eye(4)
        step[:3, :3] = A
        step[:3, 3] = mu + t - A @ mu
        V = V @ A.T + step[:3, 3]
        total = step @ total
    return V, total
