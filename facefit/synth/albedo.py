"""Subject albedo in MakeHuman UV space, and the bathing cap / hair decided per point in 3D.

The albedo is painted per texel from the texel's 3D position on the subject (a UV-space raster
of the base mesh's body faces, made once per image size): skin tone with low-frequency variation,
lips bounded by the geometric vermilion line (synth/vermilion.py; or MakeHuman's lips mask),
eyelids from MakeHuman's UV mask, the skin inside the lid margins pink (synth/fissure.py: the
caruncle), eyebrow strokes above the eyes. The cap and the hair
showing under it are not in the albedo (the texture stage must remove them): `cap_hair_masks`
decides them for scan points in 3D.
"""
from __future__ import annotations

import dataclasses
from functools import lru_cache

import numpy as np

from .. import makehuman as mh
from ..config import load_config, section
from ..errors import FacefitError
from .config import SynthConfig


def triangulate_quads(quads: np.ndarray, quad_uv: np.ndarray | None = None):
    """Split (q, 4) quads into (2q, 3) triangles, dropping the degenerate ones of stored triangles.

    Returns (tris (t, 3) int, tri_uv (t, 3) int or None, source quad (t,) int).
    """
    q = np.asarray(quads, np.int64)
    tris = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    src = np.concatenate([np.arange(len(q)), np.arange(len(q))])
    tuv = None if quad_uv is None else np.concatenate([quad_uv[:, [0, 1, 2]], quad_uv[:, [0, 2, 3]]])
    ok = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])
    return tris[ok], None if tuv is None else tuv[ok], src[ok]


@lru_cache(maxsize=1)
def body_triangles():
    """The base mesh's 'body' group as triangles: (tris (t, 3) int, tri_uv (t, 3, 2) float MakeHuman uv, v up)."""
    base = mh.load_base_mesh()
    gid = base["group_names"].index("body")
    sel = base["quad_group"] == gid
    tris, tuv, _ = triangulate_quads(base["quads"][sel], base["quad_uv"][sel])
    return tris, base["uv"][np.maximum(tuv, 0)]


@lru_cache(maxsize=4)
def uv_raster(size: int):
    """Which body triangle covers each texel of a (size, size) UV image, and where.

    Returns (tri (size*size,) int, -1 where no triangle; bary (size*size, 3) float). Row 0 is v = 1.
    Made by ray casting the flat UV-space mesh (Open3D), so no per-texel Python loop.
    """
    import open3d as o3d

    tris, tri_uv = body_triangles()
    flat = np.concatenate([tri_uv.reshape(-1, 2), np.zeros((len(tri_uv) * 3, 1))], 1).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(flat, np.arange(len(flat), dtype=np.uint32).reshape(-1, 3))
    c = (np.arange(size) + 0.5) / size
    U, V = np.meshgrid(c, 1.0 - c)
    rays = np.zeros((size * size, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = U.ravel(), V.ravel(), 1.0, -1.0
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    hit = np.isfinite(ans["t_hit"].numpy())
    prim = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), -1)
    buv = ans["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1 - buv[:, 0] - buv[:, 1], buv[:, 0], buv[:, 1]], 1)
    return prim, bary


@lru_cache(maxsize=4)
def texel_samples(size: int):
    """What the albedo of a (size, size) image needs that does not depend on the subject (once per process).

    Returns (texels (k,) int: the covered texels' flat indices, row 0 is v = 1; weights: (k, 19158) scipy
    CSR matrix of barycentric weights, so positions = weights @ base_vertices; uv (k, 2) float the
    texel centres; lips (k,), eyelids (k,) float: MakeHuman's UV masks sampled there).
    """
    from scipy.sparse import csr_matrix

    prim, bary = uv_raster(size)
    tris, _ = body_triangles()
    n_base = len(mh.load_base_mesh()["vertices"])
    texels = np.flatnonzero(prim >= 0)
    k = len(texels)
    weights = csr_matrix((bary[texels].ravel(), (np.repeat(np.arange(k), 3), tris[prim[texels]].ravel())),
                         shape=(k, n_base))
    c = (np.arange(size) + 0.5) / size
    row, col = np.divmod(texels, size)
    uv = np.stack([c[col], 1.0 - c[row]], 1)
    return texels, weights, uv, sample_mask("lips", uv), sample_mask("eyelids", uv)


def texel_positions(base_vertices: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The subject's 3D point under each texel: (positions (size*size, 3) mm, covered (size*size,) bool)."""
    texels, weights, _, _, _ = texel_samples(size)
    pos = np.zeros((size * size, 3))
    pos[texels] = weights @ np.asarray(base_vertices, np.float64)
    ok = np.zeros(size * size, bool)
    ok[texels] = True
    return pos, ok


def eye_centers(base_vertices: np.ndarray) -> np.ndarray:
    """(2, 3) eyeball centres (subject's left, right) from the helper-l-eye / helper-r-eye groups."""
    groups = mh.vertex_groups()
    return np.stack([base_vertices[groups["helper-l-eye"]].mean(0), base_vertices[groups["helper-r-eye"]].mean(0)])


def smooth_noise(shape: tuple[int, int], cells: int, rng: np.random.Generator) -> np.ndarray:
    """(h, w) smooth random field in [0, 1]: a (cells x cells) random grid upsampled bicubically."""
    import cv2

    g = rng.random((cells, cells)).astype(np.float32)
    f = cv2.resize(g, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    f -= f.min()
    return f / max(float(f.max()), 1e-9)


@lru_cache(maxsize=4)
def _mask(name: str) -> np.ndarray:
    return mh.texture_mask(name).astype(np.float32)


def sample_mask(name: str, uv: np.ndarray) -> np.ndarray:
    """(n,) bilinear samples of a MakeHuman UV mask at uv (n, 2) (v up)."""
    import cv2

    m = _mask(name)
    h, w = m.shape
    n = len(uv)
    cols = 1024  # cv2.remap maps must stay below 32767 on each side
    rows = max(1, -(-n // cols))
    x = np.zeros(rows * cols, np.float32)
    y = np.zeros(rows * cols, np.float32)
    x[:n] = uv[:, 0] * w - 0.5
    y[:n] = (1.0 - uv[:, 1]) * h - 0.5
    out = cv2.remap(m, x.reshape(rows, cols), y.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.ravel()[:n].astype(np.float64)


def skin_color(tone: float, cfg: SynthConfig) -> np.ndarray:
    """(3,) RGB skin albedo for a tone in [0, 1] (light .. dark)."""
    light, dark = np.asarray(cfg.skin_light), np.asarray(cfg.skin_dark)
    return (1 - tone) * light + tone * dark


def smooth_field(points: np.ndarray, rng: np.random.Generator, wavelength_mm: float = 60.0, terms: int = 6):
    """(n,) smooth random field in about [-1, 1] over 3D points (n, 3): a sum of random plane waves."""
    k = rng.normal(size=(terms, 3))
    k *= (2 * np.pi / wavelength_mm) / np.linalg.norm(k, axis=1, keepdims=True) * rng.uniform(0.6, 1.6, (terms, 1))
    ph = rng.uniform(0, 2 * np.pi, terms)
    return np.sin(points @ k.T + ph).sum(1) / np.sqrt(terms / 2)


def brow_mask(points: np.ndarray, eyes: np.ndarray, cfg: SynthConfig, phase: float = 0.0) -> np.ndarray:
    """(n,) eyebrow density in [0, 1] for 3D points (n, 3) on the face, from the eyeball centres (2, 3).

    Each brow is an arch above its eye, thicker at the inner end, with hair-like strokes.
    Only points within a brow's width and in front of the eye are evaluated (elsewhere it is exactly 0).
    """
    out = np.zeros(len(points))
    for eye in eyes:
        side = np.sign(eye[0]) or 1.0
        t_all = (points[:, 0] - eye[0]) * (side / cfg.brow_half_width_mm)  # > 0 towards the temple
        sel = np.flatnonzero((np.abs(t_all) < 1.0) & (points[:, 2] > eye[2] - 5.0))
        t, y = t_all[sel], points[sel, 1]
        arch = eye[1] + cfg.brow_height_mm + 3.0 * (1 - t**2) - 2.0 * np.clip(t, 0, 1)
        thick = cfg.brow_thickness_mm * (1.15 - 0.45 * np.clip((t + 1) / 2, 0, 1))
        along = np.clip(1 - np.abs(t) ** 4, 0, 1)
        across = np.exp(-(((y - arch) / thick) ** 4))
        out[sel] = np.maximum(out[sel], along * across)
    # strokes: fine stripes slanting up and out, jittered
    on = np.flatnonzero(out > 0)
    x, y = points[on, 0], points[on, 1]
    stripes = 0.5 + 0.5 * np.sin(2.2 * (np.abs(x) * 0.5 + y) + phase + 1.5 * np.sin(0.9 * x))
    out[on] *= 0.55 + 0.45 * stripes
    return out


def lash_root(lash_root_mm: float | None = None) -> float:
    """The caruncle's lid-margin distance: lash_root_mm as given, else [annotation] lash_root_mm (a
    caller without its configuration at hand)."""
    if lash_root_mm is not None:
        return float(lash_root_mm)
    from ..head_config import AnnotationConfig

    return float(section(load_config(), "annotation", AnnotationConfig).lash_root_mm)


def albedo_at(points: np.ndarray, uv: np.ndarray, eyes: np.ndarray, params: dict, cfg: SynthConfig | None = None,
              brow_height_mm: float | None = None, masks: tuple[np.ndarray, np.ndarray] | None = None,
              lash_root_mm: float | None = None) -> np.ndarray:
    """(n, 3) RGB albedo in [0, 1] of skin points: subject-frame positions (n, 3) mm with MakeHuman uv (n, 2).

    eyes (2, 3): the eyeball centres. The same function paints the UV-space albedo and colours scan hits,
    so the scan image and the truth albedo agree. masks: the lips' weight (vermilion.lip_weight) and
    the eyelids mask (sample_mask) at uv, (n,) each, when the caller has them already. lash_root_mm: the
    lid margins' rule of the caruncle (fissure.py; default [annotation] lash_root_mm).
    """
    from .vermilion import lip_weight

    cfg = cfg if cfg is not None else section(load_config(), "synth", SynthConfig)
    lash_root_mm = lash_root(lash_root_mm)
    rng = np.random.default_rng(int(params["albedo_seed"]))
    skin = skin_color(float(params["skin_tone"]), cfg)
    var = 1.0 + cfg.skin_variation * np.clip(smooth_field(points, rng), -1.5, 1.5)
    img = skin[None, :] * var[:, None]
    lips_w, lids_raw = masks if masks is not None else (lip_weight(uv, cfg), sample_mask("eyelids", uv))
    lips = np.asarray(lips_w)[:, None]
    lids = np.asarray(lids_raw)[:, None]
    img *= (1 - lips) + lips * np.asarray(cfg.lip_tint)
    img *= (1 - lids) + lids * np.asarray(cfg.eyelid_tint)
    from .fissure import caruncle_weight

    car = caruncle_weight(uv, cfg, lash_root_mm)[:, None]  # the skin inside the lid margins: caruncle and lid rims
    img *= (1 - car) + car * np.asarray(cfg.caruncle_tint)
    bcfg = cfg
    if brow_height_mm is not None:
        bcfg = dataclasses.replace(cfg, brow_height_mm=float(brow_height_mm))
    brow = brow_mask(points, eyes, bcfg, phase=float(rng.uniform(0, 2 * np.pi))) * float(params["brow_darkness"])
    hair = np.asarray(params["hair_color"])
    img = img * (1 - brow[:, None]) + hair[None] * brow[:, None]
    return np.clip(img, 0, 1)


def brow_height(head_vertices: np.ndarray, eyes: np.ndarray) -> float | None:
    """The annotated brows' mean height above the eye centres (mm), or None without brow_* feature points."""
    try:
        from ..generic import load_generic_head

        fp = load_generic_head().points("feature_points")
    except FacefitError:
        return None
    idx = [i for name, i in fp.items() if name.startswith("brow")]
    if not idx:
        return None
    return float(head_vertices[idx, 1].mean() - eyes[:, 1].mean())


def paint_albedo(base_vertices: np.ndarray, params: dict, size: int | None = None, cfg: SynthConfig | None = None,
                 brow_height_mm: float | None = None, lash_root_mm: float | None = None) -> np.ndarray:
    """The subject's (size, size, 3) uint8 RGB albedo in MakeHuman UV space (row 0 is v = 1).

    base_vertices (19158, 3) mm: the subject (subject_base_vertices); lash_root_mm: as albedo_at.
    """
    cfg = cfg if cfg is not None else section(load_config(), "synth", SynthConfig)
    lash_root_mm = lash_root(lash_root_mm)
    size = int(size or cfg.albedo_size)
    if size < 16:
        raise FacefitError(f"albedo size {size} is too small: give at least 16 texels")
    from .vermilion import lip_weight

    texels, weights, uv, _, lids = texel_samples(size)  # per process: raster, uv and masks
    pos = weights @ np.asarray(base_vertices, np.float64)
    img = np.broadcast_to(skin_color(float(params["skin_tone"]), cfg), (size * size, 3)).copy()
    eyes = eye_centers(base_vertices)
    # only the head and neck are painted in detail (the scanner sees nothing else); the body is plain skin
    head = np.flatnonzero(pos[:, 1] > eyes[:, 1].mean() - cfg.albedo_below_eyes_mm)
    masks = (lip_weight(uv[head], cfg), lids[head])
    img[texels[head]] = albedo_at(pos[head], uv[head], eyes, params, cfg, brow_height_mm, masks, lash_root_mm)
    return (img.reshape(size, size, 3) * 255 + 0.5).astype(np.uint8)


def cap_hair_masks(points: np.ndarray, eyes: np.ndarray, params: dict) -> tuple[np.ndarray, np.ndarray]:
    """Which subject-frame points (n, 3) are under the bathing cap, and which show dark hair.

    The cap covers everything above a plane `cap_front_mm` above the eye centres at the front,
    tilting down by `cap_tilt_deg` towards the back. Hair shows in a band `hair_band_mm` below the
    cap edge behind the temples, widening towards the nape. Returns (cap (n,) bool, hair (n,) bool).
    """
    mid = eyes.mean(0)
    rel = points - mid
    edge = params["cap_front_mm"] + np.tan(np.radians(params["cap_tilt_deg"])) * rel[:, 2]
    cap = rel[:, 1] > edge
    # behind the temples (z below the eyes by > 60 mm); the band grows towards the nape
    back = np.clip((-rel[:, 2] - 60.0) / 100.0, 0, 1)
    band = params["hair_band_mm"] * (0.4 + 1.6 * back)
    hair = ~cap & (rel[:, 1] > edge - band) & (back > 0) & (np.abs(rel[:, 0]) < 95.0)
    return cap, hair


def eye_colors(points: np.ndarray, center: np.ndarray, params: dict, cfg: SynthConfig) -> np.ndarray:
    """(n, 3) RGB of eyeball points (subject frame): white, iris and pupil around the forward (+z) axis."""
    d = points - center
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    out = np.broadcast_to(np.asarray(cfg.eye_white), (len(points), 3)).copy()
    iris = d[:, 2] > np.cos(np.radians(28))
    pupil = d[:, 2] > np.cos(np.radians(11))
    out[iris] = params["iris_color"]
    out[pupil] = 0.04
    return out
