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
from ..config import load_config, section
from ..errors import FacefitError
from ..mesh import Mesh, apply_transform, face_normals
from . import albedo as alb
from .config import ScannerConfig, StructuredLightConfig, SynthConfig
from .hair import hair_volume_vertices, has_hair_volume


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


def _scfg(cfg: ScannerConfig | None) -> ScannerConfig:
    return cfg if cfg is not None else section(load_config(), "scanner", ScannerConfig)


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


def scan_pose(eyes: np.ndarray, rng: np.random.Generator, cfg: ScannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """(scanner_from_subject, scan_from_scanner), two 4x4 rigid transforms.

    The first turns the head a little about the eyes' midpoint (near-upright in the scanner); the
    second moves the finished scan: a uniform rotation (pose "any") or a yaw only ("upright"), plus
    a translation.
    """
    if cfg.pose not in ("any", "upright"):
        raise FacefitError(f"scanner pose '{cfg.pose}' is unknown: use \"any\" or \"upright\"")
    c = eyes.mean(0)
    t, y = np.radians(cfg.tilt_deg), np.radians(cfg.yaw_deg)
    R0 = euler_xyz(rng.uniform(-t, t), rng.uniform(-y, y), rng.uniform(-t, t) * 0.5)
    T0 = np.eye(4)
    T0[:3, :3] = R0
    T0[:3, 3] = c - R0 @ c
    T1 = np.eye(4)
    T1[:3, :3] = random_rotation(rng) if cfg.pose == "any" else euler_xyz(0, rng.uniform(-np.pi, np.pi), 0)
    T1[:3, 3] = rng.uniform(-1, 1, 3) * cfg.translation_mm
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


def grid_mesh(points: np.ndarray, valid: np.ndarray, max_edge: np.ndarray | float, wrap: bool = True):
    """Triangulate a (rows, columns, 3) range grid that wraps around in columns (a camera image: wrap False).

    Cells join their right and lower neighbours where all three corners of a triangle are valid
    and no edge is longer than max_edge (a float, or (rows, columns) per cell: the triangle uses
    its corners' largest). The seam (last column to first) is closed with copies of
    the first column's vertices so each vertex keeps one uv.
    Returns (vertices (n, 3), faces (m, 3), uv (n, 2), grid_index (rows, columns) int, -1 where none).
    """
    rows, cols = valid.shape
    # extended grid: column `cols` is a copy of column 0
    P = np.concatenate([points, points[:, :1]], 1)
    V = np.concatenate([valid, valid[:, :1] & wrap], 1)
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


def camera_rays(position: np.ndarray, target: np.ndarray, rows: int, columns: int, field_mm: float) -> np.ndarray:
    """(rows, columns, 6) float32 rays (origin, unit direction) of an upright pinhole camera at
    position (3,) looking at target (3,); field_mm: the image's height at the target's distance.
    Row 0 is the top; pixels are square."""
    forward = target - position
    dist = float(np.linalg.norm(forward))
    forward = forward / dist
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    pixel = field_mm / dist / rows  # tan of a pixel's angle, at the image centre
    x = (np.arange(columns) + 0.5 - columns / 2) * pixel
    y = (rows / 2 - np.arange(rows) - 0.5) * pixel
    d = forward + x[None, :, None] * right + y[:, None, None] * up
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    rays = np.zeros((rows, columns, 6), np.float32)
    rays[..., :3] = position
    rays[..., 3:] = d
    return rays


def _view_samples(scene, rays: np.ndarray, sv: np.ndarray, tris: np.ndarray, cast: np.ndarray | None = None) -> dict:
    """Cast rays (k, 6) into the scene (only the indices `cast` when given). Returns the hits: idx
    (ray indices), prim, buv (barycentric u, v), d (unit ray directions), pts, n (the normal facing
    the ray), cos_inc and t (range)."""
    import open3d as o3d

    cast = np.arange(len(rays)) if cast is None else cast
    ans = scene.cast_rays(o3d.core.Tensor(rays[cast]))
    t_c = ans["t_hit"].numpy()
    ok = np.isfinite(t_c)
    idx = cast[ok]
    d = rays[idx, 3:].astype(np.float64)
    t = t_c[ok].astype(np.float64)
    pts = rays[idx, :3].astype(np.float64) + t[:, None] * d
    prim = ans["primitive_ids"].numpy()[ok].astype(np.int64)
    n = face_normals(sv, tris)[prim]
    n = np.where((np.einsum("ij,ij->i", n, d) > 0)[:, None], -n, n)  # face the ray: the side seen
    return {"idx": idx, "prim": prim, "buv": ans["primitive_uvs"].numpy()[ok].astype(np.float64), "d": d,
            "pts": pts, "n": n, "cos_inc": -np.einsum("ij,ij->i", n, d), "t": t}


def _seen_from(scene, pts: np.ndarray, n: np.ndarray, to_sensor: np.ndarray, min_cos: float) -> np.ndarray:
    """(k,) bool: which surface points (k, 3) with normals n the sensor sees. to_sensor (k, 3): the
    vector from each point to the sensor (its length bounds the occlusion test): the point faces the
    sensor by at least min_cos and nothing lies between."""
    import open3d as o3d

    unit = to_sensor / np.linalg.norm(to_sensor, axis=1, keepdims=True)
    seen = np.einsum("ij,ij->i", n, unit) >= min_cos
    shadow = np.concatenate([pts + 0.2 * n, to_sensor], 1).astype(np.float32)
    return seen & ~scene.test_occlusions(o3d.core.Tensor(shadow), tnear=0.0, tfar=1.0).numpy()


def _view_image(h: dict, rows: int, cols: int, rng: np.random.Generator, cfg: ScannerConfig, subj: np.ndarray,
                part: np.ndarray, tri_uv: np.ndarray, eyes: np.ndarray, params: dict, scfg: SynthConfig,
                brow_height_mm: float | None, seen: np.ndarray, lash_root_mm: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The faults common to both scanners (grazing dropouts, hair and cap dropouts, range noise) and the
    colour image of one view. h: _view_samples' hits; seen: which hits the scanner's sensor sees (its
    own fault, _seen_from); subj: the hits in the subject frame. Returns (grid points (rows*cols, 3),
    grid valid (rows*cols,), image, the range noise's sd in mm)."""
    idx, prim, pts, d = h["idx"], h["prim"], h["pts"], h["d"]
    lo, hi = cfg.grazing_cos
    valid = (rng.random(len(idx)) >= np.clip((hi - h["cos_inc"]) / (hi - lo), 0, 1)) & seen
    pk = part[prim]
    is_eye = (pk == 1) | (pk == 2)
    cap, hair = alb.cap_hair_masks(subj, eyes, params)
    # hair with volume (synth/hair.py) takes the cap's place: its points are hair, not a cap
    volume = cap & ~is_eye if has_hair_volume(params) else np.zeros(len(idx), bool)
    cap = cap & ~volume
    # the fan closing the mouth stands for the lips' contact line (it lies nearly edge-on to the
    # rays, in the mouth): always seen, so the scan shows a closed mouth, not a slit
    valid |= (pk == 3) | (pk == 4)
    field = alb.smooth_noise((rows, cols), cfg.patch_cells, rng).ravel()[idx]
    valid &= ~(hair & (field < cfg.hair_dropout))
    back_cap = cap & (subj[:, 2] < eyes[:, 2].mean() - 60)
    field2 = alb.smooth_noise((rows, cols), cfg.patch_cells, rng).ravel()[idx]
    valid &= ~(back_cap & (field2 < cfg.cap_back_dropout))
    sigma = rng.uniform(*cfg.depth_noise_mm)
    pts = pts + (sigma * rng.standard_normal(len(pts)))[:, None] * d

    # colours: albedo under mild light from the scanner head, cap and hair painted over
    col = np.zeros((len(pts), 3))
    skin = valid & ~is_eye
    buv = h["buv"]
    bary = np.stack([1 - buv[:, 0] - buv[:, 1], buv[:, 0], buv[:, 1]], 1)
    mh_uv = np.einsum("ij,ijk->ik", bary[skin], tri_uv[prim[skin]])
    col[skin] = alb.albedo_at(subj[skin], mh_uv, eyes, params, scfg, brow_height_mm, lash_root_mm=lash_root_mm)
    col[skin & (pk == 3)] *= cfg.lip_line_shade  # where the lips meet: a shadowed line
    for k, eye in ((1, eyes[0]), (2, eyes[1])):
        m = valid & (pk == k)
        col[m] = alb.eye_colors(subj[m], eye, params, scfg)
    col[valid & cap & ~is_eye] = params["cap_color"]
    col[valid & hair & ~is_eye] = params["hair_color"]
    col[valid & volume] = params["hair_volume_color"] if volume.any() else 0.0
    light = cfg.light_ambient + cfg.light_diffuse * np.clip(h["cos_inc"], 0, 1)
    col = np.clip(col * light[:, None] + cfg.color_noise * rng.standard_normal(col.shape), 0, 1)
    if volume.any():  # drawn last: a subject without hair volume keeps its scan draw for draw
        valid, pts = hair_volume_faults(valid, pts, d, volume, rows, cols, idx, rng, cfg)
    col[~valid] = 0.0
    image = np.zeros((rows * cols, 3), np.uint8)
    image[idx] = (col * 255 + 0.5).astype(np.uint8)
    grid_valid = np.zeros(rows * cols, bool)
    grid_valid[idx] = valid
    grid_pts = np.zeros((rows * cols, 3))
    grid_pts[idx] = pts
    return grid_pts, grid_valid, image.reshape(rows, cols, 3), float(sigma)


def hair_volume_faults(valid: np.ndarray, pts: np.ndarray, d: np.ndarray, volume: np.ndarray, rows: int, cols: int,
                       idx: np.ndarray, rng: np.random.Generator, cfg: ScannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """The scanner's faults on hair with volume: hits (k,) of one view with points pts (k, 3), unit ray
    directions d (k, 3), volume (k,) bool the hits on hair, idx (k,) their grid cells of (rows, cols).
    A share hair_volume_dropout of them lost in patches, and the strands' roughness: range noise of a
    per-scan sd drawn from hair_roughness_mm, along the ray. Returns (valid (k,), pts (k, 3))."""
    field = alb.smooth_noise((rows, cols), cfg.patch_cells, rng).ravel()[idx]
    valid = valid & ~(volume & (field < cfg.hair_volume_dropout))
    rough = rng.uniform(*cfg.hair_roughness_mm)
    pts = pts + np.where(volume, rough * rng.standard_normal(len(pts)), 0.0)[:, None] * d
    return valid, pts


SCANNERS = ("cylindrical", "structured-light")


def scan_subject(base_vertices: np.ndarray, params: dict, resolution: str = "full",
                 cfg: ScannerConfig | None = None, synth_cfg: SynthConfig | None = None,
                 brow_height_mm: float | None = None, kind: str | None = None,
                 structured_light: StructuredLightConfig | None = None,
                 lash_root_mm: float | None = None) -> tuple[Scan, dict]:
    """Scan one subject. base_vertices (19158, 3) mm from subject_base_vertices.

    kind: "cylindrical" (a Cyberware-like 360-degree laser scan) or "structured-light" (one or more
    pinhole cameras with an offset projector, [scanner.structured_light]); default [scanner] kind.
    brow_height_mm: the annotated brows' height above the eyes (albedo.brow_height), else the config's.
    lash_root_mm: the caruncle's lid-margin rule (albedo.albedo_at; default [annotation] lash_root_mm).
    Deterministic per params["scan_seed"]. Returns (Scan, timings {stage: seconds}).
    """
    import time

    import open3d as o3d

    cfg = _scfg(cfg)
    scfg = synth_cfg if synth_cfg is not None else section(load_config(), "synth", SynthConfig)
    sl = structured_light or section(load_config(), "scanner.structured_light", StructuredLightConfig)
    lash_root_mm = alb.lash_root(lash_root_mm)
    kind = kind or cfg.kind
    if kind not in SCANNERS:
        raise FacefitError(f"scanner '{kind}' is unknown: use one of {', '.join(SCANNERS)}")
    if resolution not in ("full", "low"):
        raise FacefitError(f"resolution '{resolution}' is unknown: use full or low")
    # the structured-light section overrides the shared fault and pose settings
    kcfg = cfg.for_kind(kind, sl)
    rows, cols = (kcfg.rows, kcfg.columns) if resolution == "full" else (kcfg.rows_low, kcfg.columns_low)
    rng = np.random.default_rng(int(params["scan_seed"]))
    t0 = time.perf_counter()
    eyes = alb.eye_centers(base_vertices)
    T0, T1 = scan_pose(eyes, rng, kcfg)
    tris, tri_uv, part, mouth = _scene_topology()
    subject_scene = scene_vertices(base_vertices, mouth)
    if has_hair_volume(params):  # the scalp pushed out to the hair's surface (the truth head stays the skull)
        subject_scene, _ = hair_volume_vertices(subject_scene, tris[(part == 0) | (part == 4)], eyes, params,
                                                scfg.hair_volume_clumps, scfg.hair_volume_ear_clear_mm)
    sv = apply_transform(T0, subject_scene)  # scanner frame
    y_top = eyes[:, 1].mean() + cfg.top_above_eyes_mm
    y_bot = eyes[:, 1].mean() - cfg.bottom_below_eyes_mm
    tri_y = sv[:, 1][tris]  # (t, 3) corner heights
    near = (tri_y.max(1) > y_bot - cfg.scene_margin_mm) | (part > 0)
    near &= tri_y.min(1) < y_top + 1.0
    tris, tri_uv, part, tri_y = tris[near], tri_uv[near], part[near], tri_y[near]
    scene = o3d.t.geometry.RaycastingScene()  # one scene per subject: the scan and the camera test
    scene.add_triangles(sv.astype(np.float32), tris.astype(np.uint32))
    subject_from_scanner = np.linalg.inv(T0)
    times = {"ray_casting": 0.0, "faults": 0.0, "colors": 0.0, "grid_mesh": 0.0}
    views = []  # (grid points, grid valid, image, max edge per cell, wrap)

    if kind == "cylindrical":
        on_skin = np.zeros(len(sv), bool)
        on_skin[tris[part == 0].ravel()] = True
        head_pts = sv[on_skin]
        head_pts = head_pts[head_pts[:, 1] > eyes[:, 1].mean() - 60]
        center = np.array([(head_pts[:, 0].min() + head_pts[:, 0].max()) / 2,
                           (head_pts[:, 2].min() + head_pts[:, 2].max()) / 2])
        rays = cylinder_rays(center, y_top, y_bot, rows, cols, cfg.radius_mm).reshape(-1, 6)
        # only rows within the scene's height can hit: the rest are misses without casting
        ys = rays[:, 1]
        h = _view_samples(scene, rays, sv, tris, np.nonzero((ys <= tri_y.max() + 1.0) & (ys >= tri_y.min() - 1.0))[0])
        t1 = time.perf_counter()
        times["ray_casting"] += t1 - t0
        # the triangulation camera sits above the laser: a point is seen when it faces the camera and
        # nothing lies between (under the chin and the nose is lost, the eyelids are not)
        el = np.radians(cfg.camera_elevation_deg)
        to_cam = -h["d"] * np.cos(el) + np.array([0.0, np.sin(el), 0.0])
        seen = _seen_from(scene, h["pts"], h["n"], to_cam * cfg.radius_mm, cfg.camera_min_cos)
        t2 = time.perf_counter()
        times["faults"] += t2 - t1
        pts, ok, image, sigma = _view_image(h, rows, cols, rng, cfg, apply_transform(subject_from_scanner, h["pts"]),
                                            part, tri_uv, eyes, params, scfg, brow_height_mm, seen, lash_root_mm)
        times["colors"] += time.perf_counter() - t2
        # a depth jump is an edge much longer than the local sample spacing (rows: dy; columns: dtheta * rho)
        rho = np.linalg.norm((pts[:, [0, 2]] - center), axis=1)
        spacing = np.maximum((y_top - y_bot) / rows, 2 * np.pi / cols * rho)
        views.append((pts, ok, image, cfg.max_edge_spacings * spacing, True))
    else:
        # cameras on a circle around the face's centre (below the eyes), each with its projector
        # beside it: a point is sampled when both see it
        target = eyes.mean(0) - np.array([0.0, sl.aim_below_eyes_mm, 0.0])
        for yaw in sl.views_yaw_deg:
            t1 = time.perf_counter()
            R = euler_xyz(0.0, np.radians(yaw), 0.0)
            cam = target + R @ np.array([0.0, 0.0, sl.distance_mm])
            projector = cam + R @ np.array([sl.baseline_mm, 0.0, 0.0])
            rays = camera_rays(cam, target, rows, cols, sl.field_mm).reshape(-1, 6)
            h = _view_samples(scene, rays, sv, tris)
            t2 = time.perf_counter()
            times["ray_casting"] += t2 - t1
            seen = _seen_from(scene, h["pts"], h["n"], projector - h["pts"], kcfg.camera_min_cos)
            t3 = time.perf_counter()
            times["faults"] += t3 - t2
            subj = apply_transform(subject_from_scanner, h["pts"])
            pts, ok, image, sigma = _view_image(h, rows, cols, rng, kcfg, subj, part, tri_uv, eyes, params, scfg,
                                                brow_height_mm, seen, lash_root_mm)
            times["colors"] += time.perf_counter() - t3
            # a depth jump: an edge much longer than a pixel's footprint at that range
            rng_mm = np.zeros(rows * cols)
            rng_mm[h["idx"]] = h["t"]
            spacing = rng_mm * sl.field_mm / sl.distance_mm / rows
            views.append((pts, ok, image, kcfg.max_edge_spacings * spacing, False))

    t3 = time.perf_counter()
    parts_v, parts_f, parts_uv, grids = [], [], [], []
    offset = 0
    for k, (pts, ok, image, limit, wrap) in enumerate(views):
        v, f, uv, gi = grid_mesh(pts.reshape(rows, cols, 3), ok.reshape(rows, cols), limit.reshape(rows, cols), wrap)
        uv[:, 0] = (uv[:, 0] + k) / len(views)  # the views' images side by side in one texture
        parts_v.append(v)
        parts_f.append(f + offset)
        parts_uv.append(uv)
        grids.append(np.where(gi >= 0, gi + offset, -1))
        offset += len(v)
    T = T1 @ T0
    # the grid's subject-frame geometry moves with the scan; vertices were in the scanner frame
    mesh = Mesh(apply_transform(T1, np.concatenate(parts_v)), np.concatenate(parts_f), uv=np.concatenate(parts_uv),
                texture=np.concatenate([v[2] for v in views], 1))
    times["grid_mesh"] = time.perf_counter() - t3
    valid = np.concatenate([v[1].reshape(rows, cols) for v in views], 1)
    info = {"scanner": kind, "rows": rows, "columns": cols * len(views), "depth_noise_mm": sigma,
            "n_valid": int(valid.sum()), "resolution": resolution}
    return Scan(mesh, T, valid, np.concatenate(grids, 1), info), times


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
