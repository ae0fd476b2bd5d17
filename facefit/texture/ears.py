"""Ear textures (paper section 6.3, Eq. 16-19).

The ears fold over themselves and do not project onto the head's cylinder, so each ear takes its own
texture. The reference ear mesh (the generic head's ear, placed on the fit's ear by a Procrustes
similarity; or the fit's own ear) is projected into the scan's colour image by a local 3D -> pixel
map fitted on the scan vertices around the ear (a cylindrical image, a camera view or a texture
atlas chart: whatever the scan's uv is). Its 14 feature points are then brought onto the subject's
ear points in the image: global alignment (Eq. 16-17: rotation from P2P7, scales s_u, s_v, centres),
then local adaptation (Eq. 18-19, mu = 1/20 of the reference ear's diagonal). The image positions of
the ear's vertices, normalised over a crop of the colour image, are its texture coordinates.

The subject's ear points in the image are the fit's ear points projected by the same map
(automatic), or given pixels (`read_ear_points`, `--ear-points FILE`): the paper's hand-placed points.

Which texture an ear gets:
- "scan": the image shows the ear (its footprint is at least min_seen_fraction scanned skin and the
  image sees it at least min_view_cos squarely): the subject's own pixels; unscanned or hair pixels
  inside the crop are inpainted.
- "mirror": otherwise, the other ear's texture when that one is "scan" (MakeHuman's mirror map).
- "skin": otherwise, a reference ear in MakeHuman's ear uv layout painted with the subject's skin
  colour (read next to the ear) and shaded by ambient occlusion of the fit's ear folds.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..errors import FacefitError
from ..mesh import Mesh, procrustes, vertex_normals
from .ears_config import EarConfig

SIDES = ("l", "r")
EAR_POINT_NAMES = ("sa", "sba", "pra", "pa", "obs", "obi", "t", "tragus", "antitragus", "concha", "crus",
                   "antihelix", "lobule", "helix")


@dataclass(frozen=True)
class EarTexture:
    """One ear's texture.

    side "l" / "r" (the subject's own); faces (k,) int indices into the generic head's faces that take
    this texture; face_uv (k, 3, 2) float in [0, 1], v up, per face corner; image (h, w, 3) uint8;
    report: output only (mode, seen fraction, feature points, timings)."""

    side: str
    faces: np.ndarray
    face_uv: np.ndarray
    image: np.ndarray
    report: dict


# --------------------------------------------------------------------------------------------------
# the generic head's ears
@dataclass(frozen=True)
class EarTopology:
    """One ear of the generic head: vertices (n,) int head vertex indices; faces (k,) int head face
    indices (every corner an ear vertex); local_faces (k, 3) int into `vertices`; points {name:
    position in `vertices`} for the 14 ear points (names without the ear_<side>_ prefix)."""

    side: str
    vertices: np.ndarray
    faces: np.ndarray
    local_faces: np.ndarray
    points: dict


@lru_cache(maxsize=2)
def ear_topology(side: str) -> EarTopology:
    """The generic head's ear on `side` ('l' or 'r')."""
    from ..generic import load_generic_head

    if side not in SIDES:
        raise FacefitError(f"ear side '{side}' is unknown: use 'l' or 'r'")
    head = load_generic_head()
    ev = head.ear_vertices(side)
    inside = np.zeros(head.n_vertices, bool)
    inside[ev] = True
    faces = np.flatnonzero(inside[head.faces].all(1))
    local = np.full(head.n_vertices, -1, np.int64)
    local[ev] = np.arange(len(ev))
    pts = head.points("ear_points")
    prefix = f"ear_{side}_"
    points = {}
    for name, v in pts.items():
        if name.startswith(prefix):
            if local[v] < 0:
                raise FacefitError(f"ear point {name} is not in the ear's vertex set: fix facefit/data/ear_points.json")
            points[name[len(prefix):]] = int(local[v])
    return EarTopology(side, ev, faces, local[head.faces[faces]], points)


@lru_cache(maxsize=1)
def ear_mirror() -> np.ndarray:
    """(n_ear,) int: for each vertex of the right ear (ear_topology('r').vertices order), the position
    of its mirror partner in the left ear's vertices (MakeHuman's mirror map). Kept in
    $FACEFIT_HOME/cache, keyed by the ears' vertices and the mirror file: reading MakeHuman's text
    mirror map and base mesh is 0.03 s of an ear step of 0.02-0.08 s."""
    import hashlib

    from .. import makehuman as mh
    from ..array_cache import load_arrays, save_arrays
    from ..assets import asset_path, facefit_home
    from ..generic import load_generic_head

    head = load_generic_head()
    left, right = ear_topology("l"), ear_topology("r")
    key = hashlib.sha256(left.vertices.tobytes() + right.vertices.tobytes() + head.base_index.tobytes()
                         + asset_path("mesh_metadata/hm08.mirror").read_bytes()).hexdigest()[:16]
    cache = facefit_home() / "cache" / f"ear_mirror_{key}"
    try:
        return np.array(load_arrays(cache, ("mirror",), mmap=False)["mirror"])
    except (OSError, ValueError):
        pass  # not made yet: made below
    mirrored = head.head_index(mh.mirror_map()[head.base_index[right.vertices]])
    pos = {int(v): i for i, v in enumerate(left.vertices)}
    if any(int(v) not in pos for v in mirrored):
        raise FacefitError("the ears' vertex sets are not mirror images: fix facefit/data/ear_points.json")
    out = np.array([pos[int(v)] for v in mirrored])
    try:
        save_arrays(cache, {"mirror": out})
    except OSError:
        pass  # a read-only cache: computed again next time
    return out


# --------------------------------------------------------------------------------------------------
# Eq. 16-19
def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    if n < 1e-12:
        raise FacefitError("two ear feature points coincide: place the ear points apart")
    return v / n


def global_alignment(source: dict, target: dict, cfg: EarConfig) -> np.ndarray:
    """(2, 3) affine map x' = S R (x - p_c) + p*_c (Eq. 16) from the 2D ear points source -> target.

    source, target {name: (2,)} hold at least the five global points (cfg.axis_points = P2, P7,
    cfg.width_point = P5, cfg.front_points = P_l, P_g). theta is the angle from P2P7 to P2*P7*;
    s_u, s_v as Eq. 17; the scales act along the reference ear's own axes (P2P7 and its normal), which
    are the paper's u and v for an upright ear; the centre p_c is the midpoint of P5 and P^m, the
    midpoint of P_l and P_g."""
    a, b = cfg.axis_points
    front, lower = cfg.front_points
    w = cfg.width_point

    def frame(p):
        pm = 0.5 * (np.asarray(p[front], float) + np.asarray(p[lower], float))
        p5 = np.asarray(p[w], float)
        return 0.5 * (p5 + pm), np.asarray(p[b], float) - np.asarray(p[a], float), np.linalg.norm(p5 - pm)

    c, axis, width = frame(source)
    c_t, axis_t, width_t = frame(target)
    if width < 1e-9 or width_t < 1e-9:
        raise FacefitError("the ear's back point and front midpoint coincide: check the ear points")
    s_v = np.linalg.norm(axis_t) / max(np.linalg.norm(axis), 1e-12)
    s_u = width_t / width
    ua, ut = _unit(axis), _unit(axis_t)
    cos, sin = ua @ ut, ua[0] * ut[1] - ua[1] * ut[0]
    R = np.array([[cos, -sin], [sin, cos]])
    n = np.array([-ua[1], ua[0]])
    S = s_v * np.outer(ua, ua) + s_u * np.outer(n, n)
    M = R @ S
    return np.concatenate([M, (c_t - M @ c)[:, None]], 1)


def adaptation_kernel(x: np.ndarray, p: np.ndarray, mu: float) -> np.ndarray:
    """(n, N) Eq. 18's weights (w_i - l_ij) / (w_i (N - 1)) exp(-l_ij / mu) of points x (n, 2) to the
    feature points p (N, 2), with l_ij = |x_i - p_j| and w_i = sum_j l_ij (Eq. 19)."""
    N = len(p)
    if N < 2:
        raise FacefitError("the local adaptation needs at least two ear feature points")
    L = np.linalg.norm(x[:, None, :] - p[None, :, :], axis=2)
    w = np.maximum(L.sum(1, keepdims=True), 1e-12)
    return (w - L) / (w * (N - 1)) * np.exp(-L / mu)


def local_adaptation(x: np.ndarray, p: np.ndarray, p_target: np.ndarray, mu: float, mode: str) -> np.ndarray:
    """(n, 2) displacements of the globally aligned ear vertices x (n, 2) (Eq. 18).

    p (N, 2) the aligned feature points, p_target (N, 2) their targets. mode "paper": Eq. 18 as
    printed (dP_j = p*_j - p'_j weighted; a feature point itself moves only about 1/(N-1) of its
    dP, since the weights sum to one before the decay); "interpolate": the same kernel with
    coefficients solved so that every feature point meets its target; "none": no displacement."""
    dP = p_target - p
    if mode == "none":
        return np.zeros_like(x)
    K = adaptation_kernel(x, p, mu)
    if mode == "paper":
        return K @ dP
    if mode != "interpolate":
        raise FacefitError(f"local adaptation '{mode}' is unknown: use interpolate, paper or none")
    C = np.linalg.solve(adaptation_kernel(p, p, mu), dP)
    return K @ C


# --------------------------------------------------------------------------------------------------
# the scan's image near an ear
@dataclass(frozen=True)
class ImageMap:
    """A polynomial map from scan-frame points (mm) to image pixels (x right, y down, pixel centres
    at integers): centre (3,), scale (mm), coef (n_terms, 2), degree; rms_px its fitting residual;
    n_points the scan vertices it was fitted on; faces (k, 3) the scan triangles of its chart."""

    centre: np.ndarray
    scale: float
    coef: np.ndarray
    degree: int
    rms_px: float
    n_points: int
    faces: np.ndarray

    def __call__(self, X: np.ndarray) -> np.ndarray:
        return _poly_terms((np.asarray(X, float) - self.centre) / self.scale, self.degree) @ self.coef

    def jacobian(self) -> np.ndarray:
        """(2, 3) pixels per mm at the centre."""
        return self.coef[1:4].T / self.scale


def _poly_terms(Z: np.ndarray, degree: int) -> np.ndarray:
    """(n, n_terms) monomials of Z (n, 3) up to degree 1 or 2 (1, x, y, z first)."""
    cols = [np.ones(len(Z)), Z[:, 0], Z[:, 1], Z[:, 2]]
    if degree >= 2:
        cols += [Z[:, i] * Z[:, j] for i in range(3) for j in range(i, 3)]
    return np.stack(cols, 1)


def uv_to_pixels(uv: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """(n, 2) pixel coordinates (x right, y down, pixel centres at integers) of uv (n, 2) (v up) in an
    image of shape (h, w, ...)."""
    h, w = shape[:2]
    return np.stack([uv[:, 0] * w - 0.5, (1.0 - uv[:, 1]) * h - 0.5], 1)


def pixels_to_uv(px: np.ndarray, origin: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(n, 2) uv in [0, 1] (v up) of pixels px (n, 2) over a crop with top-left pixel origin (2,) and
    size (w, h)."""
    u = (px[:, 0] - origin[0] + 0.5) / size[0]
    v = 1.0 - (px[:, 1] - origin[1] + 0.5) / size[1]
    return np.clip(np.stack([u, v], 1), 0.0, 1.0)


def fit_image_map(scan: Mesh, image_shape: tuple[int, ...], near: np.ndarray, normal: np.ndarray,
                  cfg: EarConfig) -> tuple[ImageMap | None, float]:
    """The local 3D -> pixel map of the scan's image around the points near (k, 3) (the ear).

    Scan vertices within cfg.map_margin_mm of near's box, on triangles whose uv edges do not jump
    (one view or atlas chart), grouped into connected charts; each chart with at least
    cfg.map_min_points vertices gets a least-squares polynomial map; the chart that sees the ear's side
    (plane normal `normal` (3,)) best, by vertex count times view cosine, wins. Returns (map or None,
    its view cosine: |det(J B)| / (sigma_1 sigma_2), 1 when the image sees the ear face-on)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if scan.uv is None or scan.is_point_cloud:
        return None, 0.0
    lo, hi = near.min(0) - cfg.map_margin_mm, near.max(0) + cfg.map_margin_mm
    V = scan.vertices
    # one axis over every vertex, the other two over the survivors (3x fewer comparisons)
    idx = np.flatnonzero((V[:, 0] >= lo[0]) & (V[:, 0] <= hi[0]))
    W = V[idx]
    idx = idx[(W[:, 1] >= lo[1]) & (W[:, 1] <= hi[1]) & (W[:, 2] >= lo[2]) & (W[:, 2] <= hi[2])]
    if len(idx) < cfg.map_min_points:
        return None, 0.0
    sel = np.zeros(len(V), bool)
    sel[idx] = True
    f0 = np.flatnonzero(sel[scan.faces[:, 0]])
    F = scan.faces[f0]
    F = F[sel[F[:, 1]] & sel[F[:, 2]]]
    uv = scan.uv
    jump = np.abs(uv[F] - uv[np.roll(F, 1, axis=1)]).max(axis=(1, 2))
    F = F[jump < cfg.uv_jump]
    if len(F) == 0:
        return None, 0.0
    used, inv = np.unique(F, return_inverse=True)
    inv = inv.reshape(F.shape)
    e = np.concatenate([inv[:, [0, 1]], inv[:, [1, 2]]])
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(used), len(used)))
    _, label = connected_components(g, directed=False)
    counts = np.bincount(label)
    centre = near.mean(0)
    scale = max(float(np.linalg.norm(near.max(0) - near.min(0))) / 2, 1.0)
    best, best_score, best_cos = None, -1.0, 0.0
    for lab in np.flatnonzero(counts >= cfg.map_min_points):
        vid = used[label == lab]
        X, P = V[vid], uv_to_pixels(uv[vid], image_shape)
        A = _poly_terms((X - centre) / scale, cfg.map_degree)
        coef, *_ = np.linalg.lstsq(A, P, rcond=None)
        rms = float(np.sqrt(((A @ coef - P) ** 2).sum(1).mean()))
        faces = F[label[inv[:, 0]] == lab]
        m = ImageMap(centre, scale, coef, cfg.map_degree, rms, len(vid), faces)
        cos = _view_cos(m.jacobian(), normal)
        score = len(vid) * cos
        if score > best_score:
            best, best_score, best_cos = m, score, cos
    return best, best_cos


def raster_mask(shape: tuple[int, int], triangles: np.ndarray) -> np.ndarray:
    """(h, w) bool: pixels covered by triangles (k, 3, 2) given in pixel coordinates.

    Triangles outside the image are skipped; those smaller than 1.5 pixels (a dense range grid: about
    two per pixel) are splatted at their corners and the gaps closed (3 x 3), the rest filled (OpenCV)."""
    import cv2

    h, w = shape
    mask = np.zeros(shape, np.uint8)
    if len(triangles) == 0:
        return mask.astype(bool)
    lo, hi = triangles.min(1), triangles.max(1)
    inside = (hi[:, 0] >= -0.5) & (hi[:, 1] >= -0.5) & (lo[:, 0] <= w - 0.5) & (lo[:, 1] <= h - 0.5)
    triangles, lo, hi = triangles[inside], lo[inside], hi[inside]
    small = (hi - lo).max(1) < 1.5
    if small.any():
        c = np.round(triangles[small].reshape(-1, 2)).astype(np.int64)
        ok = (c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)
        splat = np.zeros(shape, np.uint8)
        splat[c[ok, 1], c[ok, 0]] = 1
        mask |= cv2.morphologyEx(splat, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    if (~small).any():
        pts = np.round((triangles[~small] + 0.5) * 16).astype(np.int32)  # 4 bits of sub-pixel precision
        cv2.fillPoly(mask, list(pts), 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def _to_lab(rgb: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(np.asarray(rgb, np.float32).reshape(1, -1, 3) / 255.0, cv2.COLOR_RGB2Lab).reshape(-1, 3)


def skin_colour(fit, image: np.ndarray, side: str, cfg: EarConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """The subject's skin next to the ear on `side`: (median RGB (3,) 0-255, robust Lab sd (3,), samples).

    Bound fit vertices (not on the ear) within cfg.skin_ring_mm of that side's cfg.skin_landmarks (the
    cheek between the ear and the eye: hair and caps cover the skin above and behind the ear); with
    fewer than 10 of them, all bound vertices; with none, cfg.default_skin."""
    from scipy.spatial import cKDTree

    from ..generic import load_generic_head

    ok = fit.bound & np.isfinite(fit.uv).all(1)
    ok[ear_topology(side).vertices] = False
    idx = np.flatnonzero(ok)
    lm = load_generic_head().points("landmarks")
    anchors = [lm[f"{n}_{side}"] for n in cfg.skin_landmarks if f"{n}_{side}" in lm]
    if len(idx) and anchors:
        d, _ = cKDTree(fit.vertices[anchors]).query(fit.vertices[idx], distance_upper_bound=cfg.skin_ring_mm)
        ring = idx[np.isfinite(d)]
        if len(ring) >= 10:
            idx = ring
    if len(idx) == 0:
        rgb = np.asarray(cfg.default_skin, float)
        return rgb, np.full(3, cfg.skin_min_sd), 0
    px = np.round(uv_to_pixels(fit.uv[idx], image.shape)).astype(int)
    h, w = image.shape[:2]
    px = np.clip(px, 0, [w - 1, h - 1])
    rgb = image[px[:, 1], px[:, 0]].astype(float)
    lab = _to_lab(rgb)
    med = np.median(lab, 0)
    sd = 1.4826 * np.median(np.abs(lab - med), 0)
    return np.median(rgb, 0), np.maximum(sd, cfg.skin_min_sd), len(idx)


def ambient_occlusion(vertices: np.ndarray, faces: np.ndarray, which: np.ndarray, n_rays: int,
                      max_mm: float) -> np.ndarray:
    """(k,) fraction in [0, 1] of n_rays cosine-distributed rays from the vertices `which` (k,) of the
    mesh (vertices (n, 3), faces (m, 3)) that hit the mesh within max_mm (folds shade, open skin not)."""
    import open3d as o3d

    if n_rays == 0:
        return np.zeros(len(which))
    N = vertex_normals(vertices, faces)[which]
    # a fixed spiral of directions on the hemisphere (cosine weighted), deterministic
    i = np.arange(n_rays) + 0.5
    r, phi = np.sqrt(i / n_rays), i * np.pi * (3 - np.sqrt(5))
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1 - r * r)], 1)
    t1 = np.cross(N, np.where(np.abs(N[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(N, t1)
    d = local[None, :, 0:1] * t1[:, None] + local[None, :, 1:2] * t2[:, None] + local[None, :, 2:3] * N[:, None]
    o = np.broadcast_to((vertices[which] + 0.05 * N)[:, None], d.shape)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(vertices.astype(np.float32), faces.astype(np.uint32))
    rays = np.concatenate([o, d], 2).reshape(-1, 6).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(len(which), n_rays)
    return (t < max_mm).mean(1)


# --------------------------------------------------------------------------------------------------
def ear_config(cfg: dict | EarConfig | None = None) -> EarConfig:
    """The [texture.ears] section of a configuration dict (default: the loaded configuration)."""
    from ..config import load_config, section

    if isinstance(cfg, EarConfig):
        return cfg
    return section(cfg if cfg is not None else load_config(), "texture.ears", EarConfig)


def normalise_ear_points(points: dict | None) -> dict[str, np.ndarray]:
    """Given ear points as {"ear_l_sa": (x, y), ...} or {"l": {"sa": (x, y), ...}, "r": {...}} (pixels)
    -> {"ear_l_sa": (2,) float}; unknown names and malformed points are refused."""
    out: dict[str, np.ndarray] = {}
    valid = {f"ear_{s}_{n}" for s in SIDES for n in EAR_POINT_NAMES}
    for key, value in (points or {}).items():
        if key in SIDES and isinstance(value, dict):
            items = {f"ear_{key}_{n}": v for n, v in value.items()}
        else:
            items = {key: value}
        for name, xy in items.items():
            if name not in valid:
                import difflib

                close = difflib.get_close_matches(name, sorted(valid), n=1)
                hint = f": did you mean {close[0]}?" if close else " (names are ear_l_sa, ear_r_pa, ...)"
                raise FacefitError(f"unknown ear point '{name}'{hint}")
            p = np.asarray(xy, float)
            if p.shape != (2,) or not np.isfinite(p).all():
                raise FacefitError(f"ear point '{name}' must be [x, y] pixels, got {xy!r}")
            out[name] = p
    return out


def read_ear_points(path: str | Path, image_shape: tuple[int, ...] | None = None) -> dict[str, np.ndarray]:
    """Ear feature points from a JSON file: {name: (2,) pixel (x right, y down, pixel centres at integers)}.

    Format: {"image_size": [w, h] (optional: checked against the colour image), "units": "px" (default)
    or "uv" (u right, v up in [0, 1]: needs image_shape or image_size), "points": {"ear_l_sa": [x, y],
    ...}}; the points may also be given per side, {"l": {"sa": [x, y], ...}, "r": {...}}, under
    "points" or at the top level. Names: ear_<side>_<point>, point one of EAR_POINT_NAMES; any subset
    (given points replace the automatic ones; an ear given at least 4 points is textured from them even
    where the scan's uv does not reach it)."""
    path = Path(path)
    if not path.is_file():
        raise FacefitError(f"ear points file {path} not found: give a JSON file (see docs/ears_and_morph.md)")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FacefitError(f"ear points file {path} is not valid JSON ({exc}): fix the file") from None
    try:
        return parse_ear_points(data, image_shape)
    except FacefitError as exc:
        raise FacefitError(f"ear points file {path}: {exc}") from None


def parse_ear_points(data: dict, image_shape: tuple[int, ...] | None = None) -> dict[str, np.ndarray]:
    """read_ear_points' format, already parsed from JSON (a dict), -> {"ear_l_sa": (2,) pixel}. A dict
    of points alone ({"ear_l_sa": [x, y]} or {"l": {"sa": [x, y]}}) is taken as pixels."""
    if not isinstance(data, dict):
        raise FacefitError("the ear points must be an object: write {\"points\": {\"ear_l_sa\": [x, y], ...}}")
    if "ears" in data and isinstance(data["ears"], dict) and "points" not in data:
        data = {**data, "points": data["ears"]}
    if "points" in data:
        pts = data["points"]
    else:
        pts = {k: v for k, v in data.items() if k not in ("image_size", "units")}
    if not isinstance(pts, dict) or not pts:
        raise FacefitError("no ear points: write {\"points\": {\"ear_l_sa\": [x, y], ...}}")
    size = data.get("image_size")
    if size is not None and image_shape is not None and list(size) != [image_shape[1], image_shape[0]]:
        raise FacefitError(f"the ear points are for a {size[0]} x {size[1]} image, the colour image is "
                           f"{image_shape[1]} x {image_shape[0]}: give the points of this scan's image")
    out = normalise_ear_points(pts)
    units = data.get("units", "px")
    if units not in ("px", "uv"):
        raise FacefitError(f"ear point units '{units}' are unknown: use px or uv")
    if units == "uv":
        shape = image_shape if image_shape is not None else (None if size is None else (size[1], size[0]))
        if shape is None:
            raise FacefitError("the ear points are in uv: give their image_size [w, h]")
        out = {k: uv_to_pixels(v[None], shape)[0] for k, v in out.items()}
    return out


def automatic_ear_points(fit, scan: Mesh, image_shape: tuple[int, ...], cfg: EarConfig | dict | None = None
                         ) -> dict[str, np.ndarray]:
    """The automatic ear points {"ear_l_sa": (2,) pixel, ...} of both ears the scan's image reaches
    (the fit's ear points through the local map): write them with write_ear_points, correct them by
    hand and give them back with --ear-points."""
    cfg = ear_config(cfg)
    out = {}
    for side in SIDES:
        ef, _ = fit_ear_in_image(fit, scan, image_shape, side, cfg)
        if ef is not None:
            out.update({f"ear_{side}_{n}": np.asarray(p, float) for n, p in ef.target_points.items()})
    return out


def write_ear_points(path: str | Path, points: dict, image_shape: tuple[int, ...]) -> Path:
    """Write {name: (2,) pixel} in read_ear_points' format (atomically)."""
    from ..pipeline.cache import atomic_write_json

    return atomic_write_json(path, {"image_size": [int(image_shape[1]), int(image_shape[0])],
                                    "points": {k: [round(float(v[0]), 3), round(float(v[1]), 3)] for k, v in points.items()}})


# --------------------------------------------------------------------------------------------------
def _check_inputs(fit, scan: Mesh, image: np.ndarray) -> None:
    from ..generic import load_generic_head

    n = load_generic_head().n_vertices
    if fit.vertices.shape != (n, 3):
        raise FacefitError(f"the fit has {len(fit.vertices)} vertices, the generic head {n}: give a fit of this facefit")
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] < 3 or image.dtype != np.uint8:
        raise FacefitError(f"the colour image must be (h, w, 3) uint8, got {image.shape} {image.dtype}: read it as RGB")
    if scan.uv is not None and len(scan.uv) != scan.n_vertices:
        raise FacefitError("the scan's uv do not match its vertices: read the scan with facefit.io.read_scan")


def _lateral(fit, side: str) -> np.ndarray:
    """(3,) unit vector out of the head's `side` in the scan frame."""
    R = fit.scan_from_head[:3, :3]
    return _unit(R @ np.array([1.0 if side == "l" else -1.0, 0.0, 0.0]))


@dataclass(frozen=True)
class EarFit:
    """The 2D fit of one ear in the colour image (pixels: x right, y down, pixel centres at integers).

    image_map: the local 3D -> pixel map; view_cos: how squarely the image sees the ear's side;
    reference (n, 2): the reference ear's vertices projected; aligned (n, 2): after the global
    alignment (Eq. 16-17); adapted (n, 2): after the local adaptation (Eq. 18-19), the ear's texture
    positions; source_points, target_points {name: (2,)}: the reference ear's projected points and the
    subject's; mu_px: Eq. 18's decay; report: figures (output only)."""

    side: str
    image_map: ImageMap
    view_cos: float
    reference: np.ndarray
    aligned: np.ndarray
    adapted: np.ndarray
    source_points: dict
    target_points: dict
    mu_px: float
    report: dict


def fit_ear_in_image(fit, scan: Mesh, image_shape: tuple[int, ...], side: str, cfg: EarConfig,
                     given: dict | None = None) -> tuple[EarFit | None, dict]:
    """Fit the reference ear of `side` to the subject's ear in the scan's colour image (shape (h, w, 3)).

    given: optional {"ear_<side>_<point>": (2,) pixel} replacing the automatic target points (the
    fit's ear points projected by the local map). Returns (EarFit, report) or (None, report with the
    reason) when the scan's texture does not reach the ear and fewer than 4 points are given."""
    from ..generic import load_generic_head

    top = ear_topology(side)
    X_fit = fit.vertices[top.vertices]
    rep: dict = {"side": side}
    lateral = _lateral(fit, side)
    m, view_cos = fit_image_map(scan, image_shape, X_fit, lateral, cfg)
    prefix = f"ear_{side}_"
    given_px = {k[len(prefix):]: np.asarray(v, float) for k, v in (given or {}).items() if k.startswith(prefix)}
    if m is None and len(given_px) >= 4:
        # the paper's case: hand-placed points in an image the scan's uv does not reach near the ear
        names = sorted(given_px)
        Xg = X_fit[[top.points[n] for n in names]]
        centre, scale = Xg.mean(0), max(float(np.linalg.norm(np.ptp(Xg, 0))) / 2, 1.0)
        A = _poly_terms((Xg - centre) / scale, 1)
        coef, *_ = np.linalg.lstsq(A, np.array([given_px[n] for n in names]), rcond=None)
        m = ImageMap(centre, scale, coef, 1, float("nan"), len(names), np.zeros((0, 3), np.int64))
        view_cos = _view_cos(m.jacobian(), lateral)
        rep["map_from_given_points"] = True
    rep["view_cos"] = round(view_cos, 3)
    if m is None:
        rep["reason"] = "the scan's texture does not reach this ear"
        return None, rep
    rep["map"] = {"rms_px": round(m.rms_px, 3), "points": m.n_points, "degree": m.degree}
    if cfg.reference_mesh == "generic":
        G = load_generic_head().vertices[top.vertices]
        T = procrustes(G, X_fit, scale=True)
        X_ref = G @ T[:3, :3].T + T[:3, 3]
    else:
        X_ref = X_fit
    E = m(X_ref)  # (n, 2) the reference ear projected into the image
    names = list(top.points)
    P = {n: E[top.points[n]] for n in names}
    P_auto = m(X_fit[[top.points[n] for n in names]])
    P_star = {n: given_px.get(n, P_auto[i]) for i, n in enumerate(names)}
    A = global_alignment(P, P_star, cfg)
    E1 = E @ A[:, :2].T + A[:, 2]
    p1 = np.array([E1[top.points[n]] for n in names])
    ps = np.array([P_star[n] for n in names])
    diag = float(np.linalg.norm(np.ptp(E1, 0)))
    mu = cfg.mu_fraction * diag
    U = E1 + local_adaptation(E1, p1, ps, mu, cfg.local_adaptation)
    res_global = float(np.linalg.norm(p1 - ps, axis=1).mean())
    res_local = float(np.linalg.norm(np.array([U[top.points[n]] for n in names]) - ps, axis=1).mean())
    rep.update({"mu_px": round(mu, 3), "ear_diagonal_px": round(diag, 2),
                "points_px": {n: [round(float(v[0]), 2), round(float(v[1]), 2)] for n, v in P_star.items()},
                "points_given": sorted(given_px),
                "point_error_px": {"global": round(res_global, 3), "local": round(res_local, 3)}})
    return EarFit(side, m, view_cos, E, E1, U, P, P_star, mu, rep), rep


def _view_cos(J: np.ndarray, normal: np.ndarray) -> float:
    """How squarely a map with Jacobian J (2, 3) sees the plane with `normal` (3,): |det(J B)| /
    (sigma_1 sigma_2), B an orthonormal basis of the plane; 1 face-on, 0 edge-on."""
    n = _unit(np.asarray(normal, float))
    B = np.linalg.svd(np.eye(3) - np.outer(n, n))[0][:, :2]
    sv = np.linalg.svd(J, compute_uv=False)
    return float(abs(np.linalg.det(J @ B)) / max(sv[0] * sv[1], 1e-12))


def _fit_side(fit, scan: Mesh, image: np.ndarray, side: str, cfg: EarConfig, given: dict) -> dict:
    """The 2D ear fit and the "scan" texture of one side (keys image, uv), or the reason it has none."""
    import cv2

    t0 = time.perf_counter()
    top = ear_topology(side)
    ef, rep = fit_ear_in_image(fit, scan, image.shape, side, cfg, given)
    if ef is None:
        rep["seen_fraction"] = 0.0
        return rep
    U, m, view_cos = ef.adapted, ef.image_map, ef.view_cos

    # the crop of the image under the ear and how much of it is scanned skin
    h, w = image.shape[:2]
    lo = np.floor(U.min(0) - cfg.crop_margin_px).astype(int)
    hi = np.ceil(U.max(0) + cfg.crop_margin_px).astype(int)
    lo_c, hi_c = np.maximum(lo, 0), np.minimum(hi, [w - 1, h - 1])
    if (hi_c - lo_c < 2).any():
        rep["seen_fraction"] = 0.0
        rep["reason"] = "the ear falls outside the colour image"
        return rep
    crop = np.ascontiguousarray(image[lo_c[1]:hi_c[1] + 1, lo_c[0]:hi_c[0] + 1, :3])
    ch, cw = crop.shape[:2]
    foot = raster_mask((ch, cw), U[top.local_faces] - lo_c)
    if len(m.faces):
        covered = raster_mask((ch, cw), uv_to_pixels(scan.uv[m.faces].reshape(-1, 2), image.shape).reshape(-1, 3, 2) - lo_c)
    else:
        covered = np.ones((ch, cw), bool)  # given points in an image with no scan chart: trust the image
    skin_rgb, skin_sd, n_skin = skin_colour(fit, image, side, cfg)
    lab = _to_lab(crop.reshape(-1, 3)).reshape(ch, cw, 3)
    med = _to_lab(skin_rgb[None])[0]
    skin_like = (np.abs(lab - med) / skin_sd <= cfg.skin_max_sigma).all(2)
    seen = covered & skin_like
    seen_fraction = float(seen[foot].mean()) if foot.any() else 0.0
    if (seen & foot).sum() >= cfg.tone_min_pixels:
        # the ear's own colour where the image shows it, for the skin-tone ear (ears are often redder than cheeks)
        rep["ear_rgb"] = np.median(crop[seen & foot].astype(float), 0)
    rep.update({"seen_fraction": round(seen_fraction, 3),
                "covered_fraction": round(float(covered[foot].mean()) if foot.any() else 0.0, 3),
                "skin_rgb": [round(float(c), 1) for c in skin_rgb], "skin_samples": n_skin})
    if seen_fraction < cfg.min_seen_fraction or view_cos < cfg.min_view_cos:
        rep["reason"] = (f"the image shows {seen_fraction:.0%} of the ear as skin (needs {cfg.min_seen_fraction:.0%})"
                         if seen_fraction < cfg.min_seen_fraction else
                         f"the image sees the ear's side at cos {view_cos:.2f} (needs {cfg.min_view_cos:.2f})")
        rep["seconds"] = round(time.perf_counter() - t0, 4)
        return rep
    hole = (~seen).astype(np.uint8)
    if hole.any() and cfg.inpaint_radius_px > 0:
        crop = cv2.inpaint(crop, hole, cfg.inpaint_radius_px, cv2.INPAINT_TELEA)
    k = int(np.ceil(cfg.min_image_px / ch))
    if k > 1:
        crop = cv2.resize(crop, (cw * k, ch * k), interpolation=cv2.INTER_CUBIC)
    rep["uv"] = pixels_to_uv(U, lo_c, np.array([cw, ch]))
    rep["image"] = crop
    rep["crop_px"] = [int(lo_c[0]), int(lo_c[1]), int(cw), int(ch)]
    rep["seconds"] = round(time.perf_counter() - t0, 4)
    return rep


def skin_ear(fit, image: np.ndarray, side: str, cfg: EarConfig, tone: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray, dict]:
    """The skin-tone reference ear of one side: (image (s, s, 3) uint8, face_uv (k, 3, 2), report).

    Laid out in MakeHuman's ear uv (the generic head's face_uv, stretched to [0, 1]); each triangle
    painted with `tone` (RGB 0-255: the ear's own seen pixels) or else the subject's cheek colour,
    darkened by the ambient occlusion of the fit's ear."""
    import cv2

    from ..generic import load_generic_head

    head = load_generic_head()
    top = ear_topology(side)
    fuv = head.face_uv[top.faces]
    lo, hi = fuv.reshape(-1, 2).min(0), fuv.reshape(-1, 2).max(0)
    span = np.maximum(hi - lo, 1e-9)
    pad = 2.0 / cfg.skin_image_px
    face_uv = pad + (1 - 2 * pad) * (fuv - lo) / span
    rgb, _, n_skin = skin_colour(fit, image, side, cfg)
    tone_from = "cheek"
    if tone is not None:
        rgb, tone_from = np.asarray(tone, float), "ear"
    ao = ambient_occlusion(fit.vertices, fit.faces, top.vertices, cfg.ao_rays if cfg.ao_strength > 0 else 0, cfg.ao_max_mm)
    shade = 1.0 - cfg.ao_strength * ao[top.local_faces].mean(1)  # (k,)
    s = cfg.skin_image_px
    img = np.empty((s, s, 3), np.uint8)
    img[:] = np.clip(rgb, 0, 255).astype(np.uint8)
    px = uv_to_pixels(face_uv.reshape(-1, 2), (s, s)).reshape(-1, 3, 2)
    pts = np.round((px + 0.5) * 16).astype(np.int32)
    colours = np.clip(rgb[None] * shade[:, None], 0, 255)
    for tri, col in zip(pts, colours):
        cv2.fillConvexPoly(img, tri, tuple(float(c) for c in col), lineType=cv2.LINE_AA, shift=4)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return img, face_uv, {"skin_rgb": [round(float(c), 1) for c in rgb], "skin_samples": n_skin, "tone_from": tone_from,
                          "occlusion_mean": round(float(ao.mean()), 3)}


def ear_textures(fit, scan: Mesh, image: np.ndarray, cfg: EarConfig | dict | None = None,
                 points: dict | None = None) -> list[EarTexture]:
    """The two ear textures [left, right] of a fit.

    fit: facefit.register.fit.FitResult (generic topology, scan frame, uv into `image`); scan: the scan
    Mesh with per-vertex uv (n, 2) into image (h, w, 3) uint8; cfg: the [texture.ears] section
    (EarConfig, or a whole configuration dict, or None: the loaded configuration's); points: optional
    given ear points that replace the automatic ones: {"ear_l_sa": (x, y), ...} or {"l": {"sa": (x, y)},
    ...} in pixels (read_ear_points' result), or an ear-points file's parsed JSON (parse_ear_points). Each ear's report says which texture it got ("scan", "mirror", "skin") and why."""
    t0 = time.perf_counter()
    cfg = ear_config(cfg)
    _check_inputs(fit, scan, image)
    image = np.asarray(image)[..., :3]
    given = parse_ear_points(points, image.shape) if points else {}
    sides = {s: _fit_side(fit, scan, image, s, cfg, given) for s in SIDES}
    out = []
    for side in SIDES:
        t1 = time.perf_counter()
        rep = sides[side]
        top = ear_topology(side)
        other = sides["r" if side == "l" else "l"]
        if "image" in rep:
            mode, img, fuv = "scan", rep.pop("image"), rep.pop("uv")[top.local_faces]
        elif cfg.fallback == "mirror" and "image" in other:
            mirror = ear_mirror()
            # the right ear's vertex v takes the left ear's uv at its mirror partner, and vice versa
            uv_other = other["uv"]
            if side == "r":
                uv = uv_other[mirror]
            else:
                uv = np.empty_like(uv_other)
                uv[mirror] = uv_other
            mode, img, fuv = "mirror", other["image"], uv[top.local_faces]
        else:
            img, fuv, srep = skin_ear(fit, image, side, cfg, rep.get("ear_rgb"))
            mode = "skin"
            rep.update(srep)
        rep["mode"] = mode
        rep["seconds"] = round(rep.get("seconds", 0.0) + time.perf_counter() - t1, 4)
        out.append((side, top.faces.copy(), np.ascontiguousarray(fuv, np.float64), img, rep))
    total = time.perf_counter() - t0
    result = []
    for side, faces, fuv, img, rep in out:
        rep = {k: v for k, v in rep.items() if k not in ("image", "uv", "ear_rgb")}
        rep["seconds_both_ears"] = round(total, 4)
        result.append(EarTexture(side, faces, fuv, np.ascontiguousarray(img), rep))
    return result
