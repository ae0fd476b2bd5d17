"""Rigid normalisation (registration step 2): a similarity (rotation, uniform scale, translation)
taking the generic head onto a scan in ANY pose.

What a wrong pose cannot fake is the nose: the generic head's nose tip (pronasale) goes onto one of
the scan's most PROMINENT points (the most outstanding along their own normal against their
neighbourhood; `point_prominence`), with the template's tip normal along the scan's and a roll
about it. Those candidates x rolls (a few hundred hypotheses, independent of the scan's pose, of
caps, shoulders, and of how much of the head was scanned) are refined all at once by a batched rigid
point-to-plane ICP on a few face-template points, whose nearest scan points come from a lookup grid
(`nearest_grid`), and scored by the fraction of template points with a nearby scan point whose
normal agrees; a second batched pass on the best adds uniform scale. The best few distinct poses (by
the inner face's score and by the whole face's, alternating) get a short batched, trimmed ICP on the
inner face (eyes, nose, mouth, chin: caps, hair, neck and shoulders do not pull it) that drops
correspondences beyond `fine_max_mm` (on a one-sided scan the template's unscanned half would
pull towards the scan's edge), and are ranked by the face score times the fraction of the scan
(above the neck) lying on the generic head (`scan_coverage`: a wrong pose leaves much of the scan in
the air). The face score is the whole inner face's or, when larger, `side_weight` times its
better half's (`side_face_score`): a one-sided scan shows only half a face. A cascade keeps the
common case cheap: only when the best inner-face score is weak or another pose scores nearly as
well are more starts refined and the wider set of candidates and rolls tried (`wide_*`). When
even that scores low, principal-axes and FPFH + RANSAC hypotheses are tried as well (`use_fpfh`). A
best score under `min_score` means the scan is not a face: FacefitError. The keys are those of
[register.rigid] (RigidConfig).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..errors import FacefitError
from ..mesh import Mesh, apply_transform, orient_normals_outward, rotation_from_vector, winding_points_outward
from ..threads import in_thread
from .config import RigidConfig


@dataclass
class PointSet:
    """Points (n, 3) float with unit normals (n, 3) float and a KD-tree over the points."""

    points: np.ndarray
    normals: np.ndarray

    def __post_init__(self):
        self.tree = cKDTree(self.points)


def similarity_matrix(scale: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 matrix of x -> scale * R x + t."""
    T = np.eye(4)
    T[:3, :3] = scale * np.asarray(R)
    T[:3, 3] = t
    return T


def decompose_similarity(T: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale, R (3, 3), t (3,)) of a 4x4 similarity."""
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    return s, T[:3, :3] / s, T[:3, 3].copy()


def sample_surface(mesh: Mesh, n: int, seed: int = 0, outward: bool | None = None,
                   face_normal: np.ndarray | None = None, area_normal: np.ndarray | None = None) -> PointSet:
    """About n points (area-uniform on a mesh, a random subset of a cloud) with outward unit normals.
    outward: whether the mesh's faces already point outward (None: find out, mesh.winding_points_outward);
    face_normal (m, 3): outward unit normals to give the samples instead of their triangles' own
    (ScanSurface.face_normal, smoothed over normal_scale_mm); area_normal (m, 3) (with face_normal):
    unit normals averaged over a few mm, and each triangle drawn by its area projected on its one
    (projected_areas): the crumpled triangles of rough hair (1 mm of range noise on 1 mm spacing) add
    40 % to a head's area and would take the face's share of the samples."""
    rng = np.random.default_rng(seed)
    if mesh.is_point_cloud:
        import open3d as o3d

        idx = rng.choice(mesh.n_vertices, min(n, mesh.n_vertices), replace=False)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(mesh.vertices[idx]))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
        return PointSet(mesh.vertices[idx], orient_normals_outward(mesh.vertices[idx], np.asarray(pc.normals)))
    if face_normal is not None:
        # the fit samples one scan surface several times (the pose from given points, the prior, each
        # retried pose): the areas of its triangles are computed once
        area = _scan_face_areas(mesh, face_normal, area_normal)
        f = _area_weighted_faces(rng, area, n)
        tri_f = mesh.vertices[mesh.faces[f]]
        return PointSet(_barycentric_points(rng, n, tri_f), face_normal[f])
    # one gather and one cross product over all faces serve the areas and the sampled normals
    tri = mesh.vertices[mesh.faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(fn, axis=1)
    f = _area_weighted_faces(rng, area, n)
    pts = _barycentric_points(rng, n, tri[f])
    nrm = fn[f] / np.maximum(2 * area[f], 1e-300)[:, None]
    if outward is None:
        outward = winding_points_outward(mesh.vertices, mesh.faces)
    if not outward:
        nrm = -nrm
    return PointSet(pts, nrm)


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) float areas of the triangles faces (m, 3) int of vertices (n, 3) float: half the norm of the
    edges' cross product, per coordinate on contiguous arrays (2.5x faster than np.cross over the
    gathered (m, 3, 3) triangles, and the same arithmetic: the same bits)."""
    vt = np.ascontiguousarray(np.asarray(vertices, np.float64).T)
    a = [vt[k][faces[:, 0]] for k in range(3)]
    e1 = [vt[k][faces[:, 1]] - a[k] for k in range(3)]
    e2 = [vt[k][faces[:, 2]] - a[k] for k in range(3)]
    c0 = e1[1] * e2[2] - e1[2] * e2[1]
    c1 = e1[2] * e2[0] - e1[0] * e2[2]
    c2 = e1[0] * e2[1] - e1[1] * e2[0]
    return 0.5 * np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)


def projected_areas(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(m,) float areas of the triangles faces (m, 3) int of vertices (n, 3) float projected on the unit
    normals (m, 3) float: half the absolute dot product of the edges' cross product with them (a
    triangle tilted by theta against its normal counts cos(theta) of its area)."""
    vt = np.ascontiguousarray(np.asarray(vertices, np.float64).T)
    a = [vt[k][faces[:, 0]] for k in range(3)]
    e1 = [vt[k][faces[:, 1]] - a[k] for k in range(3)]
    e2 = [vt[k][faces[:, 2]] - a[k] for k in range(3)]
    c = (e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0])
    return 0.5 * np.abs(c[0] * normals[:, 0] + c[1] * normals[:, 1] + c[2] * normals[:, 2])


_AREAS: dict = {}  # the last scan's triangle areas, keyed by the very arrays they were computed from


def _scan_face_areas(mesh: Mesh, face_normal: np.ndarray, area_normal: np.ndarray | None = None) -> np.ndarray:
    """triangle_areas of mesh (projected_areas on area_normal (m, 3) when given), cached for as long as
    the same vertex, face, face-normal and area-normal arrays (a ScanSurface's: made once per scan and
    not changed) are passed."""
    keys = (mesh.vertices, mesh.faces, face_normal, area_normal)
    if not (len(_AREAS.get("keys", ())) == 4 and all(a is b for a, b in zip(_AREAS["keys"], keys))):
        _AREAS.clear()
        area = (triangle_areas(mesh.vertices, mesh.faces) if area_normal is None
                else projected_areas(mesh.vertices, mesh.faces, area_normal))
        _AREAS.update(keys=keys, area=area)
    return _AREAS["area"]


def _area_weighted_faces(rng: np.random.Generator, area: np.ndarray, n: int) -> np.ndarray:
    """(n,) int: faces drawn with probability proportional to area (m,)."""
    if not (area.sum() > 0):
        raise FacefitError("scan has no surface area (all triangles degenerate): give a real mesh or point cloud")
    return rng.choice(len(area), n, p=area / area.sum())


def _barycentric_points(rng: np.random.Generator, n: int, tri: np.ndarray) -> np.ndarray:
    """(n, 3) uniform random points in the triangles tri (n, 3, 3)."""
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    b = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], 1)
    return np.einsum("ij,ijk->ik", b, tri)


def face_template(head, cfg: RigidConfig, n: int) -> PointSet:
    """Points and normals of the generic head's face part (front, above the chin line)."""
    v, f = head.vertices, head.faces
    lo, hi = v.min(0), v.max(0)
    fc = v[f].mean(1)
    keep = (fc[:, 2] > lo[2] + cfg.face_min_z_frac * (hi[2] - lo[2])) & \
           (fc[:, 1] > lo[1] + cfg.face_min_y_frac * (hi[1] - lo[1]))
    sub = Mesh(v, f[keep])
    return sample_surface(sub, n, seed=1)


INNER_FACE_REGIONS = ("eyes", "nose", "mouth", "chin")  # what every face scan shows


def inner_face_vertices(head) -> np.ndarray | None:
    """(n,) bool: the generic head's inner-face vertices (regions eyes, nose, mouth, chin), or None when
    the head has no region annotations. THE face mask: the pose search's fine template and the fit's
    quality figures (face_bound_fraction) both read it."""
    try:
        idx = np.concatenate([head.region(r) for r in INNER_FACE_REGIONS])
    except FacefitError:
        return None
    mask = np.zeros(len(head.vertices), bool)
    mask[idx] = True
    return mask


def inner_face_template(head, n: int, min_triangles: int) -> PointSet | None:
    """Points and normals of the generic head's inner face (inner_face_vertices), or None when the head
    has no region annotations or fewer than min_triangles triangles there."""
    mask = inner_face_vertices(head)
    if mask is None:
        return None
    keep = mask[head.faces].all(1)
    if keep.sum() < min_triangles:
        return None
    return sample_surface(Mesh(head.vertices, head.faces[keep]), n, seed=3)


def _align_step(p, pn, q, qn, w, with_scale: bool, max_scale_step: float, max_rotation_rad: float):
    """One linearised point-to-plane step (with uniform scale unless with_scale is False) about the
    centroid of p (m, 3), its scale change capped at max_scale_step and its turn at max_rotation_rad.

    Returns a 4x4 similarity A (applied after the current transform)."""
    c = (p * w[:, None]).sum(0) / w.sum()
    d = p - c
    # residual n.(p - q) + sigma n.d + omega.(d x n) + tau.n, n the scan normal
    J = np.hstack([(qn * d).sum(1, keepdims=True), np.cross(d, qn), qn])
    r = ((p - q) * qn).sum(1)
    sw = np.sqrt(w)[:, None]
    if with_scale:
        x, *_ = np.linalg.lstsq(J * sw, -r * sw[:, 0], rcond=None)
    else:
        # rigid: the scale column left out of the solve (dropping sigma afterwards would leave
        # its share of the translation, c sigma, in the step)
        x = np.zeros(7)
        x[1:], *_ = np.linalg.lstsq(J[:, 1:] * sw, -r * sw[:, 0], rcond=None)
    # a linearised step is only trusted near zero: limit it (the next iteration continues)
    sigma = float(np.clip(x[0], -max_scale_step, max_scale_step))
    omega, tau = x[1:4], x[4:7]
    th = np.linalg.norm(omega)
    if th > max_rotation_rad:
        omega = omega * (max_rotation_rad / th)
    R = rotation_from_vector(omega)
    A = np.eye(4)
    A[:3, :3] = (1 + sigma) * R
    A[:3, 3] = c - (1 + sigma) * R @ c + tau
    return A


def icp_similarity(template: PointSet, scan: PointSet, T0: np.ndarray, iterations: int, cfg: RigidConfig,
                   trim: float, with_scale: bool = True, max_mm: float | None = None) -> np.ndarray:
    """Trimmed point-to-plane ICP (template -> scan) with uniform scale, from the 4x4 T0. Returns 4x4.
    trim: the fraction of closest correspondences kept; max_mm: correspondences farther than this are
    dropped before the trim (a partial scan: the template's unscanned part would otherwise pull
    towards the scan's edge)."""
    T = T0.copy()
    cos_min = np.cos(np.radians(cfg.icp_normal_deg))
    s_lo, s_hi = cfg.scale_min, cfg.scale_max
    for _ in range(iterations):
        s, R, _ = decompose_similarity(T)
        p = apply_transform(T, template.points)
        pn = template.normals @ R.T
        dist, j = scan.tree.query(p)
        q, qn = scan.points[j], scan.normals[j]
        ok = (pn * qn).sum(1) > cos_min
        if max_mm is not None:
            ok &= dist <= max_mm
        if ok.sum() < cfg.min_correspondences:
            ok = np.ones(len(p), bool)
        dk = dist[ok]
        cut = np.partition(dk, int(trim * (len(dk) - 1)))[int(trim * (len(dk) - 1))]
        ok &= dist <= cut
        A = _align_step(p[ok], pn[ok], q[ok], qn[ok], np.ones(ok.sum()), with_scale, cfg.step_scale_max,
                        cfg.step_rotation_max_rad)
        T = A @ T
        s_new = decompose_similarity(T)[0]
        if not (s_lo <= s_new <= s_hi):  # keep the head size plausible
            sc = np.clip(s_new, s_lo, s_hi) / s_new
            c = p[ok].mean(0)
            T = np.array([[sc, 0, 0, c[0] * (1 - sc)], [0, sc, 0, c[1] * (1 - sc)],
                          [0, 0, sc, c[2] * (1 - sc)], [0, 0, 0, 1]]) @ T
        if np.abs(A[:3, :3] - np.eye(3)).max() < 1e-5 and np.abs(A[:3, 3]).max() < 1e-4:
            break
    return T


def pose_inliers(template: PointSet, scan: PointSet, T: np.ndarray, cfg: RigidConfig) -> np.ndarray:
    """(n,) bool: template points with a scan point within the inlier distance and an agreeing normal."""
    s, R, _ = decompose_similarity(T)
    p = apply_transform(T, template.points)
    pn = template.normals @ R.T
    dist, j = scan.tree.query(p)
    return (dist < cfg.inlier_mm * s) & ((pn * scan.normals[j]).sum(1) > np.cos(np.radians(cfg.score_normal_deg)))


def pose_score(template: PointSet, scan: PointSet, T: np.ndarray, cfg: RigidConfig) -> float:
    """Fraction of template points with a scan point within the inlier distance and an agreeing normal."""
    return float(pose_inliers(template, scan, T, cfg).mean())


def _proper_signed_permutations() -> list[np.ndarray]:
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            P = np.zeros((3, 3))
            P[np.arange(3), perm] = signs
            if np.linalg.det(P) > 0:
                out.append(P)
    return out


def _principal_axes(points: np.ndarray) -> np.ndarray:
    """(3, 3) columns = principal axes (largest first), right-handed."""
    c = points - points.mean(0)
    _, vec = np.linalg.eigh(c.T @ c)
    E = vec[:, ::-1]
    if np.linalg.det(E) < 0:
        E[:, 2] = -E[:, 2]
    return E


_FPFH_TEMPLATE: dict = {}


def _fpfh_hypothesis(template: PointSet, scan: PointSet, cfg: RigidConfig, scale: float) -> np.ndarray | None:
    """Open3D FPFH + RANSAC global registration (rigid, at the given template scale), or None."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    voxel = cfg.fpfh_voxel_mm

    def prep(ps: PointSet, s: float):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ps.points * s))
        pc.normals = o3d.utility.Vector3dVector(ps.normals)
        pc = pc.voxel_down_sample(voxel)
        f = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_radius_voxels * voxel,
                                                                                max_nn=cfg.fpfh_max_neighbours))
        return pc, f

    # the template's features are the same every call: made once (a third of the cost)
    key = (id(template), scale, voxel, cfg.fpfh_radius_voxels, cfg.fpfh_max_neighbours)
    if _FPFH_TEMPLATE.get("key") != key or _FPFH_TEMPLATE.get("points") is not template.points:
        _FPFH_TEMPLATE.update(key=key, points=template.points, features=prep(template, scale))
    src, fs = _FPFH_TEMPLATE["features"]
    dst, fd = prep(scan, 1.0)
    level = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # its "too few correspondences" is noise here
    o3d.utility.random.seed(cfg.fpfh_seed)
    try:
        res = reg.registration_ransac_based_on_feature_matching(
            src, dst, fs, fd, True, cfg.fpfh_match_voxels * voxel, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(cfg.fpfh_edge_similarity),
             reg.CorrespondenceCheckerBasedOnDistance(cfg.fpfh_match_voxels * voxel)],
            reg.RANSACConvergenceCriteria(cfg.fpfh_ransac_iterations, cfg.fpfh_confidence))
    except RuntimeError:
        return None
    finally:
        o3d.utility.set_verbosity_level(level)
    T = np.asarray(res.transformation).copy()
    if not np.isfinite(T).all():
        return None
    T[:3, :3] = T[:3, :3] * scale
    return T


# -------------------------------------------------------------------------------------------
# nose-tip anchored hypotheses, refined in a batch


def point_prominence(points: np.ndarray, normals: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """(n,) float: how far each point stands out along its own normal from the centroid of its
    neighbours. points, normals (n, 3); neighbours (n, k) int indices (k nearest, itself included).
    The nose tip is the most prominent point of a face at a ~20 mm scale."""
    return ((points - points[neighbours].mean(1)) * normals).sum(1)


def pick_peaks(points: np.ndarray, value: np.ndarray, n: int, min_separation: float) -> np.ndarray:
    """(<= n,) int: indices of the largest values, each at least min_separation from the ones
    picked before (greedy non-maximum suppression). points (m, 3), value (m,)."""
    order = np.argsort(-value)
    chosen: list[int] = []
    for i in order[: 50 * n]:  # at most n picks: a short loop over candidates, not over points
        if len(chosen) >= n:
            break
        if chosen and (np.linalg.norm(points[chosen] - points[i], axis=1) < min_separation).any():
            continue
        chosen.append(int(i))
    return np.array(chosen, np.int64)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3x3 rotation taking the direction a (3,) onto b (3,) by the shortest arc."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    sv = float(np.linalg.norm(v))
    if sv < 1e-9:
        if c > 0:
            return np.eye(3)
        p = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return rotation_from_vector(np.pi * p / np.linalg.norm(p))
    return rotation_from_vector(v / sv * np.arctan2(sv, c))


@dataclass
class NearestGrid:
    """A lookup table of nearest points: for each cell of a regular grid (cell size `cell`, corner
    `origin`, `shape` cells) within reach of a point set, the index of the point nearest its centre
    (-1 elsewhere, and on the outermost layer of cells, which takes every point outside the grid).
    A lookup is an array index instead of a KD-tree descent: the batched ICP asks hundreds of
    thousands of coarse questions, and a point's true nearest neighbour is at most a cell diagonal
    nearer than the one returned."""

    origin: np.ndarray
    cell: float
    shape: np.ndarray
    index: np.ndarray

    def lookup(self, p: np.ndarray) -> np.ndarray:
        """(m,) int: the table's point for each of p (m, 3), -1 beyond its reach."""
        c = np.clip(np.floor((p - self.origin) / self.cell), 0, self.shape - 1).astype(np.int64)
        return self.index[(c[:, 0] * self.shape[1] + c[:, 1]) * self.shape[2] + c[:, 2]]


def nearest_grid(points: PointSet, cell: float, reach: float, workers: int = 1) -> NearestGrid:
    """The NearestGrid of points (a PointSet: its tree answers for the cell centres) with cells of
    `cell` mm, filled within `reach` mm of a point: only the cells near the surface are asked."""
    from scipy.ndimage import maximum_filter1d

    p = points.points
    origin = p.min(0) - reach - cell
    shape = tuple(np.floor((p.max(0) + reach + cell - origin) / cell).astype(np.int64) + 1)
    near = np.zeros(shape, np.uint8)
    near[tuple(np.floor((p - origin) / cell).astype(np.int64).T)] = 1
    # the cells within reach of an occupied one (a cube: three running maxima, one per axis)
    for axis in range(3):
        near = maximum_filter1d(near, 2 * int(np.ceil(reach / cell)) + 1, axis=axis)
    near[[0, -1]] = near[:, [0, -1]] = near[:, :, [0, -1]] = 0
    cells = np.flatnonzero(near)
    centres = origin + (np.stack(np.unravel_index(cells, shape), 1) + 0.5) * cell
    _, j = points.tree.query(centres, distance_upper_bound=reach + cell, workers=workers)
    index = np.full(near.size, -1, np.int64)
    index[cells] = np.where(j < len(p), j, -1)
    return NearestGrid(origin, float(cell), np.array(shape), index)


def _batch_matches(template: PointSet, scan: PointSet, Rs: np.ndarray, ts: np.ndarray, max_mm: float,
                   scales: np.ndarray | None = None, workers: int = 1, grid: NearestGrid | None = None):
    """Template points (h, n, 3) and normals under each pose x -> s R x + t, their nearest scan
    points' indices (h, n) and distances (h, n) (inf beyond max_mm). workers: threads of the query;
    grid: a NearestGrid of scan to look the (approximate) nearest points up in instead of its tree."""
    sR = Rs if scales is None else Rs * scales[:, None, None]
    P = template.points @ sR.transpose(0, 2, 1) + ts[:, None]
    N = template.normals @ Rs.transpose(0, 2, 1)
    if grid is None:
        d, j = scan.tree.query(P.reshape(-1, 3), distance_upper_bound=max_mm, workers=workers)
        # a miss returns index len(points): clip it (its distance stays inf, so it never counts)
        return P, N, np.minimum(j, len(scan.points) - 1).reshape(P.shape[:2]), d.reshape(P.shape[:2])
    j = grid.lookup(P.reshape(-1, 3)).reshape(P.shape[:2])
    d = np.linalg.norm(P - scan.points[j], axis=-1)
    return P, N, np.maximum(j, 0), np.where((j >= 0) & (d <= max_mm), d, np.inf)


# batch_icp refines this many poses or more in two halves, on two threads (NumPy's work on each
# half runs outside the GIL; each pose's ICP is its own, so the results are the same)
_HALVES_MIN_POSES = 4


def batch_icp(template: PointSet, scan: PointSet, Rs: np.ndarray, ts: np.ndarray, iterations: int,
              max_mm: float, cfg: RigidConfig, scales: np.ndarray | None = None, workers: int = 1,
              grid: NearestGrid | None = None, trim: float = 1.0, fit_scale: bool = True
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Point-to-plane ICP of h poses x -> s R x + t at once (template -> scan): Rs (h, 3, 3), ts (h, 3),
    scales (h,) or None (rigid) in; refined (Rs, ts, scales) out (fit_scale False: the scales stay).
    Correspondences farther than max_mm or with normals differing more than cfg.icp_normal_deg are
    dropped, and with trim < 1 all but that fraction of each pose's closest ones; one batched small
    solve per iteration, its steps capped (cfg.step_*), the scales kept within cfg.scale_min..max."""
    args = (iterations, max_mm, cfg)
    rest = (workers, grid, trim, fit_scale)
    if len(Rs) < _HALVES_MIN_POSES:
        return _batch_icp(template, scan, Rs, ts, *args, scales, *rest)
    k = len(Rs) // 2
    first = in_thread(_batch_icp, template, scan, Rs[:k], ts[:k], *args, None if scales is None else scales[:k], *rest)
    second = _batch_icp(template, scan, Rs[k:], ts[k:], *args, None if scales is None else scales[k:], *rest)
    return tuple(None if a is None else np.concatenate([a, b]) for a, b in zip(first.result(), second))


def _batch_icp(template: PointSet, scan: PointSet, Rs: np.ndarray, ts: np.ndarray, iterations: int,
               max_mm: float, cfg: RigidConfig, scales: np.ndarray | None, workers: int,
               grid: NearestGrid | None, trim: float, fit_scale: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """batch_icp of all the poses here."""
    normal_deg, scale_range = cfg.icp_normal_deg, (cfg.scale_min, cfg.scale_max)
    max_dw, max_ds = cfg.step_rotation_max_rad, cfg.step_scale_max
    cos_min = np.cos(np.radians(normal_deg))
    for _ in range(iterations):
        P, N, j, d = _batch_matches(template, scan, Rs, ts, max_mm, scales, workers, grid)
        Q, QN = scan.points[j], scan.normals[j]
        w = (np.isfinite(d) & ((N * QN).sum(-1) > cos_min)).astype(np.float64)
        if trim < 1.0:
            dd = np.sort(np.where(w > 0, d, np.inf), axis=1)
            k = (trim * np.maximum(w.sum(1) - 1, 0)).astype(np.int64)
            w *= d <= dd[np.arange(len(dd)), k][:, None]
        c = (P * w[..., None]).sum(1) / np.maximum(w.sum(1), 1.0)[:, None]
        D = P - c[:, None]
        with_scale = scales is not None and fit_scale
        cols = [np.cross(D, QN), QN] + ([(D * QN).sum(-1, keepdims=True)] if with_scale else [])
        J = np.concatenate(cols, -1)  # (h, n, 6 or 7): rotation, translation (, scale)
        r = np.where(w > 0, ((P - Q) * QN).sum(-1), 0.0)
        Jw = (J * w[..., None]).transpose(0, 2, 1)
        x = np.linalg.solve(Jw @ J + 1e-6 * np.eye(J.shape[-1]), -(Jw @ r[..., None]))[..., 0]
        om = x[:, :3]
        th = np.linalg.norm(om, axis=1, keepdims=True)
        om = np.where(th > max_dw, om * (max_dw / np.maximum(th, 1e-12)), om)  # a linearised step is trusted near 0
        dR = rotation_from_vector(om)
        f = 1.0 + np.clip(x[:, 6], -max_ds, max_ds) if with_scale else np.ones(len(Rs))
        if with_scale:
            f = np.clip(scales * f, *scale_range) / scales  # keep the head size plausible
            scales = scales * f
        Rs = dR @ Rs
        ts = f[:, None] * np.einsum("hij,hj->hi", dR, ts - c) + c + x[:, 3:6]
    return Rs, ts, scales


def batch_icp_rigid(template: PointSet, scan: PointSet, Rs: np.ndarray, ts: np.ndarray, iterations: int,
                    max_mm: float, cfg: RigidConfig, workers: int = 1, grid: NearestGrid | None = None,
                    trim: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Rigid batch_icp: refined (Rs (h, 3, 3), ts (h, 3))."""
    Rs, ts, _ = batch_icp(template, scan, Rs, ts, iterations, max_mm, cfg, workers=workers, grid=grid, trim=trim)
    return Rs, ts


def batch_pose_score(template: PointSet, scan: PointSet, Rs: np.ndarray, ts: np.ndarray, inlier_mm: float,
                     normal_deg: float, scales: np.ndarray | None = None, workers: int = 1,
                     grid: NearestGrid | None = None) -> np.ndarray:
    """(h,) fraction of template points with a scan point within inlier_mm whose normal agrees
    within normal_deg, for each pose x -> s R x + t (Rs (h, 3, 3), ts (h, 3), scales (h,) or None)."""
    P, N, j, d = _batch_matches(template, scan, Rs, ts, inlier_mm, scales, workers, grid)
    agree = (N * scan.normals[j]).sum(-1) > np.cos(np.radians(normal_deg))
    return (np.isfinite(d) & agree).mean(1)


def neighbourhood_normals(normals: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """(n, 3) unit mean of each point's neighbours' normals (normals (n, 3), neighbours (n, k) int)."""
    ns = normals[neighbours].mean(1)
    return ns / np.maximum(np.linalg.norm(ns, axis=1, keepdims=True), 1e-12)


def nose_tip_hypotheses(scan: PointSet, neighbours: np.ndarray, tip: np.ndarray, tip_normal: np.ndarray,
                        n_candidates: int, n_rolls: int, min_separation: float,
                        agree_deg: float = 180.0) -> tuple[np.ndarray, np.ndarray]:
    """Poses (Rs (h, 3, 3), ts (h, 3)) putting the template's nose tip tip (3,) with normal tip_normal
    (3,) onto each of the scan's n_candidates most prominent points (at least min_separation apart),
    its normal along the candidate's neighbourhood normal and along its own, at n_rolls rolls about it.
    Only points whose own normal agrees with their neighbourhood's within agree_deg are candidates: on
    rough hair a sample's normal is noise, and its dot with the offset from the neighbours' centroid
    makes spurious peaks of 10 mm where a nose stands out 5-10 mm."""
    nbr_n = neighbourhood_normals(scan.normals, neighbours)
    prom = point_prominence(scan.points, scan.normals, neighbours)
    if agree_deg < 180.0:
        prom = np.where((scan.normals * nbr_n).sum(1) >= np.cos(np.radians(agree_deg)), prom, -np.inf)
    cand = pick_peaks(scan.points, prom, n_candidates, min_separation)
    # the neighbourhood's normal is steadier than one sample's, but one-sided where the scan ends
    # beside the nose (a profile scan): there the point's own normal is nearer the truth, so both
    ns = nbr_n[cand]
    ns = np.concatenate([ns, scan.normals[cand]])
    at = np.concatenate([scan.points[cand]] * 2)
    A = np.stack([rotation_between(tip_normal, n) for n in ns])  # (2c, 3, 3)
    roll = np.linspace(0.0, 2 * np.pi, n_rolls, endpoint=False)
    W = (ns[:, None, :] * roll[None, :, None]).reshape(-1, 3)
    Rs = rotation_from_vector(W) @ np.repeat(A, n_rolls, axis=0)
    ts = np.repeat(at, n_rolls, axis=0) - np.einsum("hij,j->hi", Rs, tip)
    return Rs, ts


def distinct_poses(Rs: np.ndarray, ts: np.ndarray, order: np.ndarray, n: int, min_deg: float,
                   min_mm: float) -> list[int]:
    """Up to n indices in `order` whose poses differ pairwise by more than min_deg or min_mm."""
    cos_lim = 1 + 2 * np.cos(np.radians(min_deg))
    picked: list[int] = []
    for h in order:
        if len(picked) >= n:
            break
        if any(np.linalg.norm(ts[h] - ts[g]) < min_mm and np.trace(Rs[h].T @ Rs[g]) > cos_lim for g in picked):
            continue
        picked.append(int(h))
    return picked


@dataclass
class RigidTemplates:
    """The generic head's point sets for the alignment (made once per head and configuration)."""

    face: PointSet            # the face part (template_points)
    coarse: PointSet          # every k-th face point (coarse_points) for the batched ICP
    first: PointSet           # every k-th coarse point (first_points) for its first pass on all hypotheses
    inner: PointSet | None    # the inner face (regions), or None without region annotations
    inner_coarse: PointSet | None  # every k-th inner-face point (coarse_points), to rank hypotheses
    tip: np.ndarray           # (3,) the nose tip (pronasale), or the face's most forward point
    tip_normal: np.ndarray    # (3,) the mean face normal within tip_radius_mm of it
    head_surface: PointSet    # the whole generic head (scan -> head distances)
    neck_y: float             # scan points below this height (head frame) are neck and shoulders


_TEMPLATES: dict = {}


_TEMPLATE_SETS = ("face", "coarse", "first", "inner", "inner_coarse", "head_surface")
_TEMPLATE_ARRAYS = tuple(f"{s}_{a}" for s in _TEMPLATE_SETS for a in ("points", "normals")) + ("tip", "tip_normal", "neck_y")


def rigid_templates(head, cfg: RigidConfig) -> RigidTemplates:
    """The RigidTemplates of head under cfg (cached in the process, and on disk: the sampling is the
    same every call and costs 20-25 ms of every fit's start)."""
    key = (id(head), cfg.template_points, cfg.coarse_points, cfg.first_points, cfg.face_min_z_frac,
           cfg.face_min_y_frac, cfg.tip_radius_mm, cfg.head_points, cfg.inner_face_min_triangles)
    if key in _TEMPLATES and _TEMPLATES[key][0] is head:
        return _TEMPLATES[key][1]
    from ..array_cache import cached_arrays

    a = cached_arrays(_templates_cache_path(head, key[1:]), _TEMPLATE_ARRAYS, lambda: _template_arrays(head, cfg))
    sets = {name: None if not len(a[f"{name}_points"]) else PointSet(a[f"{name}_points"], a[f"{name}_normals"])
            for name in _TEMPLATE_SETS}
    out = RigidTemplates(sets["face"], sets["coarse"], sets["first"], sets["inner"], sets["inner_coarse"],
                         a["tip"], a["tip_normal"], sets["head_surface"], float(a["neck_y"][0]))
    _TEMPLATES.clear()  # one head at a time: keep the cache small
    _TEMPLATES[key] = (head, out)
    return out


def _templates_cache_path(head, settings: tuple):
    """FACEFIT_HOME/cache/rigid_templates_<key>: keyed by the head (its exact vertices, faces,
    landmarks and regions), the settings, this module's source and facefit's version."""
    import hashlib
    import json

    import facefit

    from ..home import facefit_home

    h = hashlib.sha256()
    h.update(np.ascontiguousarray(head.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(head.faces, np.int64).tobytes())
    inner = inner_face_vertices(head)
    h.update(b"-" if inner is None else inner.tobytes())
    try:
        h.update(json.dumps(head.points("landmarks"), sort_keys=True).encode())
    except (FacefitError, KeyError, AttributeError):
        pass
    h.update(json.dumps([list(settings), facefit.__version__]).encode())
    h.update(Path(__file__).read_bytes())
    return facefit_home() / "cache" / f"rigid_templates_{h.hexdigest()[:16]}"


def _template_arrays(head, cfg: RigidConfig) -> dict[str, np.ndarray]:
    """The RigidTemplates' arrays ({set}_points, {set}_normals for _TEMPLATE_SETS, empty for a set the
    head has not; tip, tip_normal (3,), neck_y (1,))."""
    face = face_template(head, cfg, cfg.template_points)
    step = max(1, len(face.points) // cfg.coarse_points)
    coarse = PointSet(face.points[::step], face.normals[::step])
    step = max(1, len(coarse.points) // cfg.first_points)
    first = PointSet(coarse.points[::step], coarse.normals[::step])
    inner = inner_face_template(head, cfg.template_points, cfg.inner_face_min_triangles)
    try:
        tip = head.vertices[head.points("landmarks")["prn"]]
    except (FacefitError, KeyError, AttributeError):
        tip = face.points[np.argmax(face.points[:, 2])]  # MakeHuman frame: z forward
    near = np.linalg.norm(face.points - tip, axis=1) < cfg.tip_radius_mm
    n = face.normals[near].mean(0) if near.any() else np.array([0.0, 0.0, 1.0])
    inner_coarse = None
    if inner is not None:
        k = max(1, len(inner.points) // cfg.coarse_points)
        inner_coarse = PointSet(inner.points[::k], inner.normals[::k])
    lo, hi = head.vertices.min(0), head.vertices.max(0)
    sets = dict(face=face, coarse=coarse, first=first, inner=inner, inner_coarse=inner_coarse,
                head_surface=sample_surface(Mesh(head.vertices, head.faces), int(cfg.head_points), seed=4))
    out = {}
    for name, ps in sets.items():
        out[f"{name}_points"] = np.zeros((0, 3)) if ps is None else ps.points
        out[f"{name}_normals"] = np.zeros((0, 3)) if ps is None else ps.normals
    out.update(tip=np.asarray(tip, float), tip_normal=n / np.linalg.norm(n),
               neck_y=np.array([lo[1] + cfg.face_min_y_frac * (hi[1] - lo[1])]))
    return out


def _axes_and_fpfh_hypotheses(tmpl: PointSet, head, scan_ps: PointSet, cfg: RigidConfig) -> list[np.ndarray]:
    """The fallback hypotheses (4x4): the 24 matchings of principal axes at two anchors, and FPFH + RANSAC."""
    E_s = _principal_axes(scan_ps.points)
    E_t = _principal_axes(head.vertices)
    c_scan = scan_ps.points.mean(0)
    hyps = []
    for P in _proper_signed_permutations():
        R = E_s @ P @ E_t.T
        for a in (tmpl.points.mean(0), head.vertices.mean(0)):  # face-only or full-head scans
            hyps.append(similarity_matrix(1.0, R, c_scan - R @ a))
    if cfg.use_fpfh:
        T = _fpfh_hypothesis(tmpl, scan_ps, cfg, 1.0)
        if T is not None:
            hyps.append(T)
    return hyps


def scan_coverage(head_surface: PointSet, neck_y: float, scan: PointSet, T: np.ndarray, inlier_mm: float,
                  min_points: int) -> float:
    """Fraction of the scan's points above the neck (head-frame height neck_y) that lie within
    inlier_mm of the generic head under the 4x4 similarity T (head -> scan). The scan is a subset of
    a head: under the right pose nearly all of it is near the head, whatever part was scanned; a
    wrong pose leaves much of it in the air (a half-face scan cannot fake this as the face score can).
    Fewer than min_points scan points above the neck: 0."""
    s, R, t = decompose_similarity(T)
    p = (scan.points - t) @ R / s
    above = p[:, 1] > neck_y
    if above.sum() < min_points:
        return 0.0
    d, _ = head_surface.tree.query(p[above], distance_upper_bound=inlier_mm)
    return float(np.isfinite(d).mean())


def tip_pose_candidates(scan_ps: PointSet, scan_coarse: PointSet, neighbours: np.ndarray, T: RigidTemplates,
                        cfg: RigidConfig, n_candidates: int, n_rolls: int, workers: int = 1,
                        grid: NearestGrid | None = None):
    """The nose-tip hypotheses (n_candidates prominent points x 2 normals x n_rolls) after the batched
    ICP: a short rigid pass on all of them with a few template points, then, on the best
    batch_keep, a longer pass with uniform scale. Returns (Rs, ts, scales, hypotheses tried)."""
    Rs, ts = nose_tip_hypotheses(scan_ps, neighbours, T.tip, T.tip_normal, n_candidates, n_rolls,
                                 float(cfg.tip_separation_mm), float(cfg.prominence_agree_deg))
    n_hyp = len(Rs)
    first = T.first
    far = float(cfg.batch_max_mm)
    it = cfg.batch_iterations
    Rs, ts = batch_icp_rigid(first, scan_coarse, Rs, ts, int(it[0]), far, cfg, workers, grid)
    sc = batch_pose_score(first, scan_coarse, Rs, ts, far * cfg.first_score_fraction,
                          cfg.score_normal_deg + cfg.coarse_score_extra_deg, workers=workers, grid=grid)
    top = np.argsort(-sc)[: int(cfg.batch_keep)]
    # the second batch with uniform scale: an unscaled generic face misfits a small or large subject
    # so much that the inner-face score below would not tell the right pose from an upside-down one
    Rs, ts, ss = batch_icp(T.coarse, scan_coarse, Rs[top], ts[top], int(it[1]), cfg.second_batch_fraction * far, cfg,
                           np.ones(len(top)), workers, grid)
    return Rs, ts, ss, n_hyp


def pick_starts(Rs: np.ndarray, ts: np.ndarray, ss: np.ndarray, T: RigidTemplates, scan_ps: PointSet,
                scan_coarse: PointSet, cfg: RigidConfig, n_starts: int, workers: int = 1) -> list[np.ndarray]:
    """Up to n_starts distinct poses (4x4) of the batched hypotheses, for the fine fit."""
    # the pick by the inner face's score: an upside-down face template still matches a capped scan's
    # forehead and neck, but a wrong pose cannot put nose, eyes and mouth onto matching geometry
    sel = T.inner_coarse if T.inner_coarse is not None else T.coarse
    sc = batch_pose_score(sel, scan_ps, Rs, ts, cfg.inlier_mm, cfg.score_normal_deg, ss, workers)
    # ... but before the fine fit the inner face can also prefer a wrong pose whose scale collapsed:
    # the starts alternate between the best by the inner face and the best by the whole face
    far = float(cfg.batch_max_mm)
    sc_face = batch_pose_score(T.coarse, scan_coarse, Rs, ts, far * cfg.start_score_fraction,
                               cfg.score_normal_deg + cfg.coarse_score_extra_deg, ss, workers)
    order = np.stack([np.argsort(-sc), np.argsort(-sc_face)], 1).ravel()
    picked = distinct_poses(Rs, ts, order, n_starts, cfg.distinct_deg, cfg.distinct_mm)
    return [similarity_matrix(ss[h], Rs[h], ts[h]) for h in picked]


def refine_starts(starts: list[np.ndarray], T: RigidTemplates, scan_ps: PointSet, scan_coarse: PointSet,
                  cfg: RigidConfig, origin: str = "") -> list[tuple[float, np.ndarray, float, str]]:
    """(pick value, pose 4x4, inner-face score, origin) per start after a short trimmed ICP on (a
    subset of) the inner face, all starts in one batch, without correspondences beyond
    fine_max_mm; best first by the pick value: the face score (side_face_score) times how much
    of the scan lies on the head. Rigid, at the scale the face template found: on the inner face
    alone scale and depth trade off (a smaller face further forward fits about as well) and a free
    scale drifts."""
    fine = T.inner if T.inner is not None else T.face
    step = max(1, len(fine.points) // int(cfg.refine_points))
    sub = PointSet(fine.points[::step], fine.normals[::step])
    cov_w = float(cfg.coverage_weight)
    cap = cfg.fine_max_mm or None
    sides = face_sides(fine, T, float(cfg.side_band_mm))
    sw = float(cfg.side_weight)
    out = []
    if not starts:
        return out
    ss = np.array([decompose_similarity(T0)[0] for T0 in starts])
    Rs = np.stack([T0[:3, :3] for T0 in starts]) / ss[:, None, None]
    ts = np.stack([T0[:3, 3] for T0 in starts])
    Rs, ts, _ = batch_icp(sub, scan_ps, Rs, ts, cfg.icp_iterations, cap or np.inf, cfg, ss, trim=cfg.fine_trim,
                          fit_scale=False)
    for R, t, sc in zip(Rs, ts, ss):
        S = similarity_matrix(sc, R, t)
        face = pose_inliers(fine, scan_ps, S, cfg)
        face_score = float(face.mean())
        cov = scan_coverage(T.head_surface, T.neck_y, scan_coarse, S, cfg.coverage_mm, cfg.coverage_min_points)
        out.append((side_face_score(face, sides, sw) * (1 - cov_w + cov_w * cov), S, face_score, origin))
    return sorted(out, key=lambda st: -st[0])


def face_sides(template: PointSet, T: RigidTemplates, band: float) -> np.ndarray:
    """(2, n) bool: the template points (head frame) left and right of the nose tip, each half with
    the midline band `band` mm wide either side."""
    x = template.points[:, 0] - T.tip[0]  # MakeHuman frame: x across the face
    return np.stack([x <= band, x >= -band])


def side_face_score(inliers: np.ndarray, sides: np.ndarray, weight: float) -> float:
    """The face score of a pose from its template inliers (n,) bool: the whole face's fraction, or
    `weight` times the better half's (sides (2, n) bool), whichever is larger. A one-sided scan
    shows half the face: at the right pose that half matches much better than the other, while a
    wrong pose smears the template over cheek and ear and matches parts of both."""
    return max(float(inliers.mean()), weight * max(float(inliers[m].mean()) for m in sides))


def clearly_different(A: np.ndarray, B: np.ndarray, cfg: RigidConfig) -> bool:
    """Two 4x4 poses differ clearly: over alternative_min_deg of rotation or alternative_min_mm of
    translation apart."""
    return (rotation_angle_deg(A, B) > cfg.alternative_min_deg
            or float(np.linalg.norm(A[:3, 3] - B[:3, 3])) > cfg.alternative_min_mm)


@dataclass(frozen=True)
class PoseAlternative:
    """A runner-up pose of the search: similarity (4, 4) scan_from_head and its inner-face score."""

    similarity: np.ndarray
    score: float


def other_poses(finals: list[tuple], best: np.ndarray, k: int, cfg: RigidConfig) -> tuple[PoseAlternative, ...]:
    """Up to k entries of finals (value, pose, score, origin; best first) whose poses differ clearly
    (clearly_different) from the 4x4 best and from each other, in finals' order."""
    out, poses = [], [best]
    for f in finals:
        if len(out) == k:
            break
        if all(clearly_different(o, f[1], cfg) for o in poses):
            poses.append(f[1])
            out.append(PoseAlternative(np.array(f[1]), float(f[2])))
    return tuple(out)


def best_other(finals: list[tuple], best: np.ndarray, index: int, cfg: RigidConfig) -> float:
    """The largest entry `index` of finals (value, pose, score, origin) whose pose differs clearly
    (clearly_different) from the 4x4 best; 0 when there is none."""
    out = 0.0
    for f in finals:
        if clearly_different(best, f[1], cfg):
            out = max(out, f[index])
    return out


@dataclass(frozen=True)
class RigidPose:
    """Step 2's result: the similarity scan_from_head (4, 4) (generic head frame -> scan frame), its
    inner-face score and the best clearly different pose's (runner_up_score), where it came from
    (source: "search", "landmarks", "initial" or "alternative k"), the search's clearly different
    runner-up poses (alternatives, best first: a fit that binds too little is retried from them) and
    the search's account for the report (search: hypotheses, stages, seconds; output only)."""

    similarity: np.ndarray
    score: float
    runner_up_score: float
    source: str
    alternatives: tuple[PoseAlternative, ...] = ()
    search: dict = field(default_factory=dict)

    @property
    def scale(self) -> float:
        return decompose_similarity(self.similarity)[0]

    def report(self) -> dict:
        """The pose as report.json gives it."""
        out = {"score": self.score, "runner_up_score": self.runner_up_score, "scale": self.scale,
               "source": self.source, **self.search}
        if self.alternatives:
            out["alternatives"] = [{"pose": a.similarity.tolist(), "score": a.score} for a in self.alternatives]
        return out


def rigid_align(scan: Mesh, head, cfg: RigidConfig, outward: bool | None = None,
                face_normal: np.ndarray | None = None, area_normal: np.ndarray | None = None) -> RigidPose:
    """The RigidPose of a scan found by the search (source "search"): its search account holds
    scan_on_head, hypotheses (tried), fallback (the principal-axes / FPFH hypotheses ran), wide (the
    cascade's second stage ran), one_sided (the winner's better half outscored its whole face), winner
    (which stage found it: tip, wide, fallback) and seconds (per stage).

    scan: a Mesh or point cloud in mm, any pose (head-sized: io.units.check_extent_matches);
    head: the GenericHead; cfg: the [register.rigid] section; face_normal, area_normal (m, 3): the
    samples' normals and those their triangles' areas are projected on (sample_surface). FacefitError
    when nothing scores like a face."""
    clock = [time.perf_counter()]
    seconds: dict[str, float] = {}

    def lap(name: str) -> None:
        now = time.perf_counter()
        seconds[name] = seconds.get(name, 0.0) + now - clock[0]
        clock[0] = now

    scan_ps = sample_surface(scan, cfg.scan_points, outward=outward, face_normal=face_normal, area_normal=area_normal)
    T = rigid_templates(head, cfg)
    step_s = max(1, len(scan_ps.points) // cfg.coarse_scan_points)
    scan_coarse = PointSet(scan_ps.points[::step_s], scan_ps.normals[::step_s])
    fine = T.inner if T.inner is not None else T.face
    workers = int(cfg.query_workers)
    k = min(int(cfg.tip_neighbours), len(scan_ps.points))
    _, nbr = scan_ps.tree.query(scan_ps.points, k, workers=workers)
    grid = None
    if cfg.grid_mm > 0:
        grid = nearest_grid(scan_coarse, float(cfg.grid_mm), float(cfg.batch_max_mm), workers)
    lap("sample")

    # 1. nose-tip hypotheses, batched ICP, the best few distinct poses refined on the inner face
    n_first, n_wide = int(cfg.keep_best) + int(cfg.extra_starts), int(cfg.wide_starts)
    Rs, ts, ss, n_hyp = tip_pose_candidates(scan_ps, scan_coarse, nbr, T, cfg, int(cfg.tip_candidates),
                                            int(cfg.rolls), workers, grid)
    lap("batch")
    starts = pick_starts(Rs, ts, ss, T, scan_ps, scan_coarse, cfg, max(n_first, n_wide), workers)
    finals = refine_starts(starts[:n_first], T, scan_ps, scan_coarse, cfg, "tip")
    lap("refine")
    # a cascade: a weak or ambiguous pick refines more of these starts, and the wider set of
    # candidates and rolls (on a one-sided scan the right pose is often not among the first few)
    top = finals[0][2] if finals else 0.0
    wide = int(cfg.wide_candidates) > 0 and (
        top < cfg.cascade_score or best_other(finals, finals[0][1], 2, cfg) >= cfg.cascade_ambiguity * top)
    if wide:
        finals += refine_starts(starts[n_first:], T, scan_ps, scan_coarse, cfg, "tip")
        Rs, ts, ss, n = tip_pose_candidates(scan_ps, scan_coarse, nbr, T, cfg, int(cfg.wide_candidates),
                                            int(cfg.wide_rolls), workers, grid)
        n_hyp += n
        lap("batch")
        finals += refine_starts(pick_starts(Rs, ts, ss, T, scan_ps, scan_coarse, cfg, n_wide, workers), T, scan_ps,
                                scan_coarse, cfg, "wide")
        finals.sort(key=lambda st: -st[0])
        lap("refine")
    # the winner to convergence; with the distance cap only when it looks one-sided (its better half
    # scores over the whole face): a whole face needs no cap, and a capped fit locks onto any
    # face-sized curved patch (a ball) well enough to pass for a face
    sides = face_sides(fine, T, float(cfg.side_band_mm))

    def converge(start: np.ndarray) -> tuple[np.ndarray, float, bool]:
        inl = pose_inliers(fine, scan_ps, start, cfg)
        one_sided = side_face_score(inl, sides, float(cfg.side_weight)) > inl.mean()
        pose = icp_similarity(fine, scan_ps, start, cfg.fine_iterations, cfg, cfg.fine_trim, with_scale=False,
                              max_mm=(cfg.fine_max_mm or None) if one_sided else None)
        return pose, pose_score(fine, scan_ps, pose, cfg), bool(one_sided)

    converged = converge(finals[0][1]) if finals else None
    lap("final")
    fallback = False
    # judged on the converged winner: a partial scan's short refinement scores low at the right pose
    if converged is None or converged[1] < cfg.fallback_score:
        # no nose-like point led to a face (a scan without its nose?): the older, slower hypotheses
        fallback = True
        hyps = np.stack(_axes_and_fpfh_hypotheses(T.face, head, scan_coarse, cfg))
        n_hyp += len(hyps)
        # far starts (the centroids of different parts): trimmed, without a distance cap, on the tree,
        # with the first batch's few template points
        Rs, ts = batch_icp_rigid(T.first, scan_coarse, hyps[:, :3, :3], hyps[:, :3, 3], cfg.icp_iterations,
                                 np.inf, cfg, workers, trim=cfg.trim)
        sc = batch_pose_score(T.coarse, scan_coarse, Rs, ts, cfg.inlier_mm, cfg.score_normal_deg, workers=workers)
        extra = [similarity_matrix(1.0, Rs[h], ts[h]) for h in np.argsort(-sc)[: cfg.keep_best]]
        winner = finals[0][1] if finals else None
        finals = sorted(finals + refine_starts(extra, T, scan_ps, scan_coarse, cfg, "fallback"), key=lambda st: -st[0])
        lap("fallback")
        if converged is None or finals[0][1] is not winner:
            converged = converge(finals[0][1])
    best, best_score, one_sided = converged
    # the best pose clearly different from the winner, to say how ambiguous the alignment was
    runner = best_other(finals[1:], best, 2, cfg)
    coverage = scan_coverage(T.head_surface, T.neck_y, scan_coarse, best, cfg.coverage_mm, cfg.coverage_min_points)
    lap("final")
    if best_score < cfg.min_score:
        raise FacefitError(f"no face found: the scan does not look like a face (best alignment matches {100 * best_score:.0f}% "
                           "of the face template): give a face scan, or landmarks with --landmarks")
    search = {"scan_on_head": coverage, "hypotheses": n_hyp, "fallback": fallback, "wide": wide,
              "one_sided": bool(one_sided), "winner": finals[0][3], "seconds": seconds}
    return RigidPose(best, best_score, runner, "search", other_poses(finals, best, int(cfg.alternatives), cfg), search)


def rotation_angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    """Angle in degrees between the rotations of the 4x4 similarities A and B."""
    dR = A[:3, :3].T @ B[:3, :3] / (decompose_similarity(A)[0] * decompose_similarity(B)[0])
    return float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
