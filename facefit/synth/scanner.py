"""A Cyberware-like cylindrical range scanner, simulated by ray casting (Open3D RaycastingScene).

The scene is the subject's MakeHuman body near the head (the 'body' group, triangulated) plus the
eyeballs (helper-l-eye / helper-r-eye): never the generic-head mesh, so registration is not tested
on its own topology. Rays start outside a vertical cylinder and point at its axis, one column per
longitude and one row per height. The range grid becomes a triangle mesh (neighbours joined where
both are valid and no edge is long) with per-vertex uv into a registered colour image.
Faults: range noise along the ray, dropouts at grazing angles, points hidden from the triangulation camera
(under the chin), dark hair lost in patches, patches of the cap lost. A near-upright head pose
during the scan, then a random rigid move of the whole scan (and its truth).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .. import makehuman as mh
from ..config import load_config
from ..errors import FacefitError
from ..mesh import Mesh, apply_transform, face_normals
from . import albedo as alb


@dataclass
class Scan:
    """One simulated scan.

    mesh: the range mesh in the scan frame (mm) with uv (n, 2) into texture (rows, columns, 3) uint8.
    scan_from_subject: (4, 4) rigid transform, scan coords = T @ subject (MakeHuman-frame) coords.
    valid: (rows, columns) bool, which grid cells have a range sample.
    grid_index: (rows, columns) int, the mesh vertex of each cell (-1 where none).
    """

    mesh: Mesh
    scan_from_subject: np.ndarray
    valid: np.ndarray
    grid_index: np.ndarray
    info: dict


def _scfg(cfg: dict | None) -> dict:
    return cfg if cfg is not None else load_config()["scanner"]


def mouth_loop(vertices: np.ndarray, tris: np.ndarray, eyes: np.ndarray) -> np.ndarray:
    """The boundary loop of the mouth opening of a triangle mesh (vertex indices, mesh orientation).

    vertices (n, 3) mm (head frame), tris (t, 3), eyes (2, 3) the eyeball centres: the mouth is the
    opening whose centre lies on the midline (|x| < 10 mm) 40-110 mm below the eyes, the frontmost such.
    """
    from ..mesh import boundary_loops

    best, best_z = None, -np.inf
    for loop in boundary_loops(tris):
        c = vertices[loop].mean(0)
        below = eyes[:, 1].mean() - c[1]
        if abs(c[0]) < 10.0 and 40.0 < below < 110.0 and c[2] > best_z:
            best, best_z = loop, c[2]
    if best is None:
        raise FacefitError("the MakeHuman body mesh has no mouth opening below the eyes: check the assets (facefit assets)")
    return best


def drop_mouth_cavity(vertices: np.ndarray, tris: np.ndarray, tri_uv: np.ndarray, eyes: np.ndarray):
    """The body triangles (t, 3) without MakeHuman's oral cavity (its own UV island behind the lips).

    tri_uv (t, 3, 2) per-corner uv; vertices (n, 3) mm; eyes (2, 3). The cavity is the uv island
    (triangles joined by shared uv corners) centred on the midline 40-120 mm below the eyes and
    behind the eyes' plane. Returns (tris, tri_uv) without it (unchanged when there is none).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    # uv corners are shared by value (the OBJ vt index is gone): label equal uv pairs
    _, corner = np.unique(np.round(tri_uv.reshape(-1, 2), 6), axis=0, return_inverse=True)
    corner = corner.reshape(-1, 3)
    t = np.repeat(np.arange(len(tris)), 3)
    inc = coo_matrix((np.ones(len(t)), (t, corner.ravel())), shape=(len(tris), corner.max() + 1)).tocsr()
    _, label = connected_components(inc @ inc.T, directed=False)
    c = vertices[tris].mean(1)
    mid = eyes.mean(0)
    drop = np.zeros(len(tris), bool)
    for L in np.unique(label[np.linalg.norm(c - (mid - [0, 75, 0]), axis=1) < 60]):
        m = label == L
        cm = c[m].mean(0)
        if m.sum() < 0.2 * len(tris) and abs(cm[0]) < 5 and 40 < mid[1] - cm[1] < 120 and cm[2] < mid[2]:
            drop |= m
    return tris[~drop], tri_uv[~drop]


@lru_cache(maxsize=1)
def _scene_topology():
    """Triangles of the scanned parts.

    Returns (tris (t, 3), tri_uv (t, 3, 2), part (t,), mouth (k,) loop vertex indices). part is 0 skin,
    1 / 2 left / right eye, 3 the fan closing the mouth opening (to the extra vertex n_base, the
    loop's centroid: so rays do not enter the mouth and the lips meet in a line).
    """
    base = mh.load_base_mesh()
    n_base = len(base["vertices"])
    tris, tuv = alb.body_triangles()
    eyes = alb.eye_centers(base["vertices"])
    tris, tuv = drop_mouth_cavity(base["vertices"], tris, tuv, eyes)
    parts = [np.zeros(len(tris), np.int64)]
    all_t, all_uv = [tris], [tuv]
    for k, g in enumerate(("helper-l-eye", "helper-r-eye"), start=1):
        t, _, _ = alb.triangulate_quads(mh.group_quads(g))
        all_t.append(t)
        all_uv.append(np.zeros((len(t), 3, 2)))
        parts.append(np.full(len(t), k))
    loop = mouth_loop(base["vertices"], tris, eyes)
    vuv = np.zeros((n_base, 2))
    vuv[tris.ravel()] = tuv.reshape(-1, 2)  # a vertex's uv (the mouth is far from any uv seam)
    nxt = np.roll(loop, -1)
    # boundary loops run with the mesh's orientation; the fan goes the other way round
    fan = np.stack([nxt, loop, np.full(len(loop), n_base)], 1)
    fan_uv = np.stack([vuv[nxt], vuv[loop], np.broadcast_to(vuv[loop].mean(0), (len(loop), 2))], 1)
    all_t.append(fan)
    all_uv.append(fan_uv)
    parts.append(np.full(len(fan), 3))
    # the lips' inner rim (two rings of triangles around the opening) curls away from the rays
    rim = np.isin(tris, loop).any(1)
    rim = np.isin(tris, np.unique(tris[rim])).any(1)
    parts[0][rim] = 4
    return np.concatenate(all_t), np.concatenate(all_uv), np.concatenate(parts), loop


def scene_vertices(base_vertices: np.ndarray, mouth: np.ndarray) -> np.ndarray:
    """(19159, 3) the subject's base vertices plus the mouth fan's centre (the loop's centroid)."""
    return np.concatenate([base_vertices, base_vertices[mouth].mean(0, keepdims=True)])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) rotation drawn uniformly (a normalised Gaussian quaternion)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def euler_xyz(ax: float, ay: float, az: float) -> np.ndarray:
    """(3, 3) rotation Rz @ Ry @ Rx for angles in radians."""
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def scan_pose(eyes: np.ndarray, rng: np.random.Generator, cfg: dict) -> tuple[np.ndarray, np.ndarray]:
    """(scanner_from_subject, scan_from_scanner), two 4x4 rigid transforms.

    The first turns the head a little about the eyes' midpoint (near-upright in the scanner); the
    second moves the finished scan: a uniform rotation (pose "any") or a yaw only ("upright"), plus
    a translation.
    """
    if cfg["pose"] not in ("any", "upright"):
        raise FacefitError(f"scanner pose '{cfg['pose']}' is unknown: use \"any\" or \"upright\"")
    c = eyes.mean(0)
    t, y = np.radians(cfg["tilt_deg"]), np.radians(cfg["yaw_deg"])
    R0 = euler_xyz(rng.uniform(-t, t), rng.uniform(-y, y), rng.uniform(-t, t) * 0.5)
    T0 = np.eye(4)
    T0[:3, :3] = R0
    T0[:3, 3] = c - R0 @ c
    T1 = np.eye(4)
    T1[:3, :3] = random_rotation(rng) if cfg["pose"] == "any" else euler_xyz(0, rng.uniform(-np.pi, np.pi), 0)
    T1[:3, 3] = rng.uniform(-1, 1, 3) * cfg["translation_mm"]
    return T0, T1


def cylinder_rays(center_xz: np.ndarray, y_top: float, y_bottom: float, rows: int, columns: int,
                  radius: float) -> np.ndarray:
    """(rows, columns, 6) float32 rays (origin, unit direction) from a cylinder of `radius` towards its
    vertical axis through center_xz (2,). Row 0 is the top; column 0 and the last are at the back
    (the image seam), the face (+z) is in the middle."""
    theta = -np.pi + 2 * np.pi * (np.arange(columns) + 0.5) / columns
    ys = y_top - (y_top - y_bottom) * (np.arange(rows) + 0.5) / rows
    d = np.stack([np.sin(theta), np.zeros(columns), np.cos(theta)], 1)  # outward, per column
    rays = np.zeros((rows, columns, 6), np.float32)
    rays[..., 0] = center_xz[0] + radius * d[None, :, 0]
    rays[..., 1] = ys[:, None]
    rays[..., 2] = center_xz[1] + radius * d[None, :, 2]
    rays[..., 3:] = -d[None, :, :]
    return rays


def grid_mesh(points: np.ndarray, valid: np.ndarray, max_edge: np.ndarray | float):
    """Triangulate a (rows, columns, 3) range grid that wraps around in columns.

    Cells join their right and lower neighbours where all three corners of a triangle are valid
    and no edge is longer than max_edge (a float, or (rows, columns) per cell: the triangle uses
    its corners' largest). The seam (last column to first) is closed with copies of
    the first column's vertices so each vertex keeps one uv.
    Returns (vertices (n, 3), faces (m, 3), uv (n, 2), grid_index (rows, columns) int, -1 where none).
    """
    rows, cols = valid.shape
    # extended grid: column `cols` is a copy of column 0
    P = np.concatenate([points, points[:, :1]], 1)
    V = np.concatenate([valid, valid[:, :1]], 1)
    limit = np.broadcast_to(np.asarray(max_edge, np.float64), valid.shape)
    L = np.concatenate([limit, limit[:, :1]], 1)
    idx = np.arange(rows * (cols + 1)).reshape(rows, cols + 1)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, :-1], idx[1:, 1:]

    # each grid edge's length once (not once per triangle): horizontal, vertical and the b-c diagonal
    def length(e: np.ndarray) -> np.ndarray:
        return np.sqrt(np.add.reduce(e * e, axis=-1))

    horiz = length(P[:, :-1] - P[:, 1:])  # (rows, cols)
    vert = length(P[:-1] - P[1:])  # (rows - 1, cols + 1)
    diag = length(P[:-1, 1:] - P[1:, :-1])  # (rows - 1, cols)
    la, lb, lc, ld = L[:-1, :-1], L[:-1, 1:], L[1:, :-1], L[1:, 1:]
    va, vb, vc, vd = V[:-1, :-1], V[:-1, 1:], V[1:, :-1], V[1:, 1:]
    lim1 = np.maximum(np.maximum(la, lc), lb)  # triangle (a, c, b)
    ok1 = va & vc & vb & (vert[:, :-1] <= lim1) & (diag <= lim1) & (horiz[:-1] <= lim1)
    lim2 = np.maximum(np.maximum(lb, lc), ld)  # triangle (b, c, d)
    ok2 = vb & vc & vd & (diag <= lim2) & (horiz[1:] <= lim2) & (vert[:, 1:] <= lim2)
    tris = np.concatenate([np.stack([a[ok1], c[ok1], b[ok1]], 1), np.stack([b[ok2], c[ok2], d[ok2]], 1)])
    Pf = P.reshape(-1, 3)
    is_used = np.zeros(len(Pf), bool)
    is_used[tris.ravel()] = True
    used = np.flatnonzero(is_used)
    remap = np.full(len(Pf), -1, np.int64)
    remap[used] = np.arange(len(used))
    jj, ii = np.divmod(used, cols + 1)
    u = np.where(ii == cols, 1.0, (ii + 0.5) / cols)
    v = 1.0 - (jj + 0.5) / rows
    grid_index = remap.reshape(rows, cols + 1)[:, :cols].copy()
    # a first-column cell used only through its seam copy is still that cell
    seam_only = (grid_index[:, 0] < 0) & (remap.reshape(rows, cols + 1)[:, cols] >= 0)
    grid_index[seam_only, 0] = remap.reshape(rows, cols + 1)[seam_only, cols]
    return Pf[used], remap[tris], np.stack([u, v], 1), grid_index


def scan_subject(base_vertices: np.ndarray, params: dict, resolution: str = "full",
                 cfg: dict | None = None, synth_cfg: dict | None = None,
                 brow_height_mm: float | None = None) -> tuple[Scan, dict]:
    """Scan one subject. base_vertices (19158, 3) mm from subject_base_vertices.

    brow_height_mm: the annotated brows' height above the eyes (albedo.brow_height), else the config's.
    Deterministic per params["scan_seed"]. Returns (Scan, timings {stage: seconds}).
    """
    import time

    import open3d as o3d

    cfg, scfg = _scfg(cfg), synth_cfg if synth_cfg is not None else load_config()["synth"]
    if resolution not in ("full", "low"):
        raise FacefitError(f"resolution '{resolution}' is unknown: use full or low")
    rows, cols = (cfg["rows"], cfg["columns"]) if resolution == "full" else (cfg["rows_low"], cfg["columns_low"])
    rng = np.random.default_rng(int(params["scan_seed"]))
    t0 = time.perf_counter()
    eyes = alb.eye_centers(base_vertices)
    T0, T1 = scan_pose(eyes, rng, cfg)
    tris, tri_uv, part, mouth = _scene_topology()
    sv = apply_transform(T0, scene_vertices(base_vertices, mouth))  # scanner frame
    y_top = eyes[:, 1].mean() + cfg["top_above_eyes_mm"]
    y_bot = eyes[:, 1].mean() - cfg["bottom_below_eyes_mm"]
    tri_y = sv[:, 1][tris]  # (t, 3) corner heights
    near = (tri_y.max(1) > y_bot - cfg["scene_margin_mm"]) | (part > 0)
    near &= tri_y.min(1) < y_top + 1.0
    tris, tri_uv, part, tri_y = tris[near], tri_uv[near], part[near], tri_y[near]
    on_skin = np.zeros(len(sv), bool)
    on_skin[tris[part == 0].ravel()] = True
    head_pts = sv[on_skin]
    head_pts = head_pts[head_pts[:, 1] > eyes[:, 1].mean() - 60]
    center = np.array([(head_pts[:, 0].min() + head_pts[:, 0].max()) / 2,
                       (head_pts[:, 2].min() + head_pts[:, 2].max()) / 2])

    scene = o3d.t.geometry.RaycastingScene()  # one scene per subject: the scan and the camera test
    scene.add_triangles(sv.astype(np.float32), tris.astype(np.uint32))
    rays = cylinder_rays(center, y_top, y_bot, rows, cols, cfg["radius_mm"]).reshape(-1, 6)
    # only rows within the scene's height can hit: the rest are misses without casting
    ys = rays[:, 1]
    cast = np.nonzero((ys <= tri_y.max() + 1.0) & (ys >= tri_y.min() - 1.0))[0]
    ans = scene.cast_rays(o3d.core.Tensor(rays[cast]))
    t_c = ans["t_hit"].numpy()
    ok = np.isfinite(t_c)
    idx = cast[ok]  # the grid cells with a hit
    prim = ans["primitive_ids"].numpy()[ok].astype(np.int64)
    buv = ans["primitive_uvs"].numpy()[ok].astype(np.float64)
    d = rays[idx, 3:].astype(np.float64)
    pts = rays[idx, :3].astype(np.float64) + t_c[ok, None].astype(np.float64) * d
    t1 = time.perf_counter()

    n = face_normals(sv, tris)[prim]
    n = np.where((np.einsum("ij,ij->i", n, d) > 0)[:, None], -n, n)  # face the ray: the side seen
    cos_inc = -np.einsum("ij,ij->i", n, d)
    subj = apply_transform(np.linalg.inv(T0), pts)  # subject frame, for colours and the cap
    pk = part[prim]
    is_eye = (pk == 1) | (pk == 2)
    cap, hair = alb.cap_hair_masks(subj, eyes, params)

    # faults. The triangulation camera sits above the laser: a point is seen when it faces the
    # camera and nothing lies between (under the chin and the nose is lost, the eyelids are not)
    lo, hi = cfg["grazing_cos"]
    p_graze = np.clip((hi - cos_inc) / (hi - lo), 0, 1)
    valid = rng.random(len(idx)) >= p_graze
    el = np.radians(cfg["camera_elevation_deg"])
    to_cam = -d * np.cos(el) + np.array([0.0, np.sin(el), 0.0])
    shadow = np.concatenate([pts + 0.2 * n, to_cam], 1).astype(np.float32)
    seen = np.einsum("ij,ij->i", n, to_cam) >= cfg["camera_min_cos"]
    seen &= ~scene.test_occlusions(o3d.core.Tensor(shadow), tnear=0.0, tfar=cfg["radius_mm"]).numpy()
    valid &= seen
    # the fan closing the mouth stands for the lips' contact line (it lies nearly edge-on to the
    # rays, in the mouth): always seen, so the scan shows a closed mouth, not a slit
    valid |= (pk == 3) | (pk == 4)
    field = alb.smooth_noise((rows, cols), cfg["patch_cells"], rng).ravel()[idx]
    valid &= ~(hair & (field < cfg["hair_dropout"]))
    back_cap = cap & (subj[:, 2] < eyes[:, 2].mean() - 60)
    field2 = alb.smooth_noise((rows, cols), cfg["patch_cells"], rng).ravel()[idx]
    valid &= ~(back_cap & (field2 < cfg["cap_back_dropout"]))
    sigma = rng.uniform(*cfg["depth_noise_mm"])
    pts = pts + (sigma * rng.standard_normal(len(pts)))[:, None] * d

    t_faults = time.perf_counter()
    # colours: albedo under mild light from the scanner head, cap and hair painted over
    col = np.zeros((len(pts), 3))
    skin = valid & ~is_eye
    bary = np.stack([1 - buv[:, 0] - buv[:, 1], buv[:, 0], buv[:, 1]], 1)
    mh_uv = np.einsum("ij,ijk->ik", bary[skin], tri_uv[prim[skin]])
    col[skin] = alb.albedo_at(subj[skin], mh_uv, eyes, params, scfg, brow_height_mm)
    col[skin & (pk == 3)] *= cfg["lip_line_shade"]  # where the lips meet: a shadowed line
    for k, eye in ((1, eyes[0]), (2, eyes[1])):
        m = valid & (pk == k)
        col[m] = alb.eye_colors(subj[m], eye, params, scfg)
    col[valid & cap & ~is_eye] = params["cap_color"]
    col[valid & hair & ~is_eye] = params["hair_color"]
    light = cfg["light_ambient"] + cfg["light_diffuse"] * np.clip(cos_inc, 0, 1)
    col = np.clip(col * light[:, None] + cfg["color_noise"] * rng.standard_normal(col.shape), 0, 1)
    col[~valid] = 0.0
    image = np.zeros((rows * cols, 3), np.uint8)
    image[idx] = (col * 255 + 0.5).astype(np.uint8)
    image = image.reshape(rows, cols, 3)
    grid_valid = np.zeros(rows * cols, bool)
    grid_valid[idx] = valid
    grid_pts = np.zeros((rows * cols, 3))
    grid_pts[idx] = pts
    pts, valid = grid_pts, grid_valid

    t_color = time.perf_counter()
    # a depth jump is an edge much longer than the local sample spacing (rows: dy; columns: dtheta * rho)
    rho = np.linalg.norm((pts[:, [0, 2]] - center), axis=1)
    spacing = np.maximum((y_top - y_bot) / rows, 2 * np.pi / cols * rho)
    verts, faces, uv, grid_index = grid_mesh(pts.reshape(rows, cols, 3), valid.reshape(rows, cols),
                                             cfg["max_edge_spacings"] * spacing.reshape(rows, cols))
    T = T1 @ T0
    # the grid's subject-frame geometry moves with the scan; vertices were in the scanner frame
    mesh = Mesh(apply_transform(T1, verts), faces, uv=uv, texture=image)
    t2 = time.perf_counter()
    info = {"rows": rows, "columns": cols, "depth_noise_mm": float(sigma), "n_valid": int(valid.sum()),
            "resolution": resolution}
    times = {"ray_casting": t1 - t0, "faults": t_faults - t1, "colors": t_color - t_faults, "grid_mesh": t2 - t_color}
    return Scan(mesh, T, valid.reshape(rows, cols), grid_index, info), times


def visible_part(scan, direction: np.ndarray, min_cos: float):
    """The part of scan (Mesh) that one camera looking along -direction (3,) sees (a structured-light
    or one-sided view of a full scan): triangles facing it (outward normal . direction > min_cos) and
    not hidden behind other triangles (Open3D ray casting from far along direction)."""
    import open3d as o3d

    from ..mesh import face_normals, submesh

    v, f = scan.vertices, scan.faces
    n = face_normals(v, f)
    # orient the normals outward once: a scan's faces may wind either way
    if ((v[f].mean(1) - v.mean(0)) * n).sum() < 0:
        n = -n
    c = v[f].mean(1)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(v.astype(np.float32), f.astype(np.uint32))
    origin = c + direction * 1000.0
    rays = np.concatenate([origin, np.broadcast_to(-direction, origin.shape)], 1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["primitive_ids"].numpy()
    return submesh(scan, ((n @ direction) > min_cos) & (hit == np.arange(len(f))))[0]
