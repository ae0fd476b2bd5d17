"""Rigid normalisation (registration step 2): a similarity (rotation, uniform scale, translation)
taking the generic head onto a scan in ANY pose.

Several pose hypotheses (the 24 axis matchings of the scan's and the template's principal axes, at
two translations, plus FPFH + RANSAC global registration) are each refined by a few iterations of
trimmed point-to-plane ICP with uniform scale; the best few by a robust score (fraction of template
points with a scan point near them whose normal agrees) are refined to convergence and the best wins.
The template is the generic head's FACE part: scans miss the top, back and under-chin.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import FacefitError
from ..mesh import Mesh, apply_transform, face_normals, triangle_areas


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


def rodrigues(w: np.ndarray) -> np.ndarray:
    """3x3 rotation of the rotation vector w (3,)."""
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def oriented_outward(mesh: Mesh) -> bool:
    """True when the mesh's face normals point away from its centroid on (area-weighted) average."""
    fn = face_normals(mesh.vertices, mesh.faces, unit=False)
    fc = mesh.vertices[mesh.faces].mean(1)
    return float(((fc - mesh.vertices.mean(0)) * fn).sum()) >= 0.0


def sample_surface(mesh: Mesh, n: int, seed: int = 0, outward: bool | None = None) -> PointSet:
    """About n points (area-uniform on a mesh, a random subset of a cloud) with outward unit normals.
    outward: whether the mesh's faces already point outward (None: find out with oriented_outward)."""
    rng = np.random.default_rng(seed)
    if mesh.is_point_cloud:
        import open3d as o3d

        idx = rng.choice(mesh.n_vertices, min(n, mesh.n_vertices), replace=False)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(mesh.vertices[idx]))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
        # a face scan is an open shell around its centroid: orient normals away from it
        pc.orient_normals_towards_camera_location(mesh.vertices[idx].mean(0))
        return PointSet(mesh.vertices[idx], -np.asarray(pc.normals))
    area = triangle_areas(mesh.vertices, mesh.faces)
    if not (area.sum() > 0):
        raise FacefitError("scan has no surface area (all triangles degenerate): give a real mesh or point cloud")
    f = rng.choice(len(area), n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    b = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], 1)
    pts = np.einsum("ij,ijk->ik", b, mesh.vertices[mesh.faces[f]])
    tri = mesh.vertices[mesh.faces[f]]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    if not (oriented_outward(mesh) if outward is None else outward):
        nrm = -nrm
    return PointSet(pts, nrm)


def face_template(head, cfg: dict, n: int) -> PointSet:
    """Points and normals of the generic head's face part (front, above the chin line)."""
    v, f = head.vertices, head.faces
    lo, hi = v.min(0), v.max(0)
    fc = v[f].mean(1)
    keep = (fc[:, 2] > lo[2] + cfg["face_min_z_frac"] * (hi[2] - lo[2])) & \
           (fc[:, 1] > lo[1] + cfg["face_min_y_frac"] * (hi[1] - lo[1]))
    sub = Mesh(v, f[keep])
    return sample_surface(sub, n, seed=1)


def inner_face_template(head, n: int) -> PointSet | None:
    """Points and normals of the generic head's inner face (regions eyes, nose, mouth, chin), or None
    when the head has no region annotations."""
    try:
        idx = np.concatenate([head.region(r) for r in ("eyes", "nose", "mouth", "chin")])
    except FacefitError:
        return None
    mask = np.zeros(len(head.vertices), bool)
    mask[idx] = True
    keep = mask[head.faces].all(1)
    if keep.sum() < 50:
        return None
    return sample_surface(Mesh(head.vertices, head.faces[keep]), n, seed=3)


def _align_step(p, pn, q, qn, w):
    """One linearised point-to-plane step with uniform scale about the centroid of p (m, 3).

    Returns a 4x4 similarity A (applied after the current transform)."""
    c = (p * w[:, None]).sum(0) / w.sum()
    d = p - c
    # residual n.(p - q) + sigma n.d + omega.(d x n) + tau.n, n the scan normal
    J = np.hstack([(qn * d).sum(1, keepdims=True), np.cross(d, qn), qn])
    r = ((p - q) * qn).sum(1)
    sw = np.sqrt(w)[:, None]
    x, *_ = np.linalg.lstsq(J * sw, -r * sw[:, 0], rcond=None)
    # a linearised step is only trusted near zero: limit it (the next iteration continues)
    sigma = float(np.clip(x[0], -0.1, 0.1))
    omega, tau = x[1:4], x[4:7]
    th = np.linalg.norm(omega)
    if th > 0.3:
        omega = omega * (0.3 / th)
    R = rodrigues(omega)
    A = np.eye(4)
    A[:3, :3] = (1 + sigma) * R
    A[:3, 3] = c - (1 + sigma) * R @ c + tau
    return A


def icp_similarity(template: PointSet, scan: PointSet, T0: np.ndarray, iterations: int, cfg: dict,
                   with_scale: bool = True) -> np.ndarray:
    """Trimmed point-to-plane ICP (template -> scan) with uniform scale, from the 4x4 T0. Returns 4x4."""
    T = T0.copy()
    cos_min = np.cos(np.radians(cfg["icp_normal_deg"]))
    s_lo, s_hi = cfg["scale_min"], cfg["scale_max"]
    for _ in range(iterations):
        s, R, _ = decompose_similarity(T)
        p = apply_transform(T, template.points)
        pn = template.normals @ R.T
        dist, j = scan.tree.query(p)
        q, qn = scan.points[j], scan.normals[j]
        ok = (pn * qn).sum(1) > cos_min
        if ok.sum() < 20:
            ok = np.ones(len(p), bool)
        dk = dist[ok]
        cut = np.partition(dk, int(cfg["icp_trim"] * (len(dk) - 1)))[int(cfg["icp_trim"] * (len(dk) - 1))]
        ok &= dist <= cut
        A = _align_step(p[ok], pn[ok], q[ok], qn[ok], np.ones(ok.sum()))
        if not with_scale:
            sa, Ra, ta = decompose_similarity(A)
            A = similarity_matrix(1.0, Ra, ta)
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


def pose_score(template: PointSet, scan: PointSet, T: np.ndarray, cfg: dict) -> float:
    """Fraction of template points with a scan point within the inlier distance and an agreeing normal."""
    s, R, _ = decompose_similarity(T)
    p = apply_transform(T, template.points)
    pn = template.normals @ R.T
    dist, j = scan.tree.query(p)
    ok = (dist < cfg["inlier_mm"] * s) & ((pn * scan.normals[j]).sum(1) > np.cos(np.radians(cfg["score_normal_deg"])))
    return float(ok.mean())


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


def _fpfh_hypothesis(template: PointSet, scan: PointSet, cfg: dict, scale: float) -> np.ndarray | None:
    """Open3D FPFH + RANSAC global registration (rigid, at the given template scale), or None."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    voxel = cfg["fpfh_voxel_mm"]

    def prep(ps: PointSet, s: float):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ps.points * s))
        pc.normals = o3d.utility.Vector3dVector(ps.normals)
        pc = pc.voxel_down_sample(voxel)
        f = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        return pc, f

    src, fs = prep(template, scale)
    dst, fd = prep(scan, 1.0)
    try:
        res = reg.registration_ransac_based_on_feature_matching(
            src, dst, fs, fd, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
            reg.RANSACConvergenceCriteria(cfg["fpfh_ransac_iterations"], 0.999))
    except RuntimeError:
        return None
    T = np.asarray(res.transformation).copy()
    if not np.isfinite(T).all():
        return None
    T[:3, :3] = T[:3, :3] * scale
    return T


def check_scan_size(scan: Mesh, cfg: dict) -> float:
    """The scan's robust extent in mm; FacefitError when it cannot be a head (wrong units, empty)."""
    v = scan.vertices
    lo, hi = np.quantile(v, 0.01, axis=0), np.quantile(v, 0.99, axis=0)
    ext = float(np.linalg.norm(hi - lo))
    if ext < cfg["head_extent_min_mm"]:
        raise FacefitError(f"scan is only {ext:.3g} mm across, too small for a head: give --units "
                           "(m or cm?) or check the file's units")
    if ext > cfg["head_extent_max_mm"]:
        raise FacefitError(f"scan is {ext:.3g} mm across, too large for a head: give --units "
                           "(mm given as m?) or crop the scan to the head")
    return ext


def rigid_align(scan: Mesh, head, cfg: dict, outward: bool | None = None) -> tuple[np.ndarray, dict]:
    """4x4 similarity scan_from_head (generic head frame -> scan frame) and a report dict
    (score of the winner, the runner-up's score and pose distance, hypotheses tried)."""
    check_scan_size(scan, cfg)
    scan_ps = sample_surface(scan, cfg["rigid_scan_points"], outward=outward)
    tmpl = face_template(head, cfg, cfg["rigid_template_points"])
    step_t = max(1, len(tmpl.points) // cfg["rigid_coarse_points"])
    coarse = PointSet(tmpl.points[::step_t], tmpl.normals[::step_t])
    step_s = max(1, len(scan_ps.points) // cfg["rigid_coarse_scan_points"])
    scan_coarse = PointSet(scan_ps.points[::step_s], scan_ps.normals[::step_s])
    E_s = _principal_axes(scan_ps.points)
    E_t = _principal_axes(head.vertices)
    c_scan = scan_ps.points.mean(0)
    anchors = [tmpl.points.mean(0), head.vertices.mean(0)]  # face-only or full-head scans
    hyps = []
    for P in _proper_signed_permutations():
        R = E_s @ P @ E_t.T
        for a in anchors:
            hyps.append(similarity_matrix(1.0, R, c_scan - R @ a))
    if cfg["use_fpfh"]:
        T = _fpfh_hypothesis(tmpl, scan_ps, cfg, 1.0)
        if T is not None:
            hyps.append(T)
    inner = inner_face_template(head, cfg["rigid_template_points"])
    refined = []
    for T0 in hyps:
        T = icp_similarity(coarse, scan_coarse, T0, cfg["rigid_coarse_iterations"], cfg, with_scale=False)
        T = icp_similarity(coarse, scan_coarse, T, cfg["rigid_coarse_iterations"], cfg, with_scale=True)
        refined.append((pose_score(coarse if inner is None else inner, scan_ps, T, cfg), T))
    refined.sort(key=lambda st: -st[0])
    finals = []
    for _, T in refined[: cfg["rigid_keep_best"]]:
        if inner is None:
            T = icp_similarity(tmpl, scan_ps, T, cfg["rigid_fine_iterations"], cfg, with_scale=True)
            finals.append((pose_score(tmpl, scan_ps, T, cfg), T))
        else:
            # the inner face decides: caps, hair, shoulders and neck do not pull it, and a wrong pose
            # cannot put nose, eyes and mouth onto matching geometry
            T = icp_similarity(inner, scan_ps, T, cfg["rigid_fine_iterations"], cfg, with_scale=True)
            finals.append((pose_score(inner, scan_ps, T, cfg), T))
    finals.sort(key=lambda st: -st[0])
    if inner is not None:
        # the symmetric mistakes (face upside down, or back to front) as explicit last hypotheses:
        # the winner turned 180 degrees about the head's forward and up axes
        # the pivot is the nose tip: the strongest feature, which a flipped face still lines up
        try:
            c = head.vertices[head.points("landmarks")["prn"]]
        except (FacefitError, KeyError):
            c = inner.points.mean(0)
        for axis in ([0.0, 0.0, np.pi], [0.0, np.pi, 0.0]):
            F = np.eye(4)
            F[:3, :3] = rodrigues(np.array(axis))
            F[:3, 3] = c - F[:3, :3] @ c
            T = icp_similarity(inner, scan_ps, finals[0][1] @ F, cfg["rigid_coarse_iterations"], cfg, with_scale=False)
            T = icp_similarity(inner, scan_ps, T, cfg["rigid_fine_iterations"], cfg, with_scale=True)
            finals.append((pose_score(inner, scan_ps, T, cfg), T))
        finals.sort(key=lambda st: -st[0])
    best_score, best = finals[0]
    # the best pose clearly different from the winner, to say how ambiguous the alignment was
    runner = 0.0
    for sc, T in finals[1:]:
        dR = best[:3, :3].T @ T[:3, :3] / (decompose_similarity(best)[0] * decompose_similarity(T)[0])
        ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        if ang > 20 or np.linalg.norm(best[:3, 3] - T[:3, 3]) > 20:
            runner = max(runner, sc)
    s = decompose_similarity(best)[0]
    return best, {"score": best_score, "runner_up_score": runner, "scale": s, "hypotheses": len(hyps)}
