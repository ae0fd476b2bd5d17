"""The simulated lips' colour region, bounded by the generic head's geometric vermilion line.

MakeHuman's lips UV mask (textures/mpfb_lips.jpg) is a painter's soft mask: on the base head its
border runs 1-2.5 mm above the upper lip's convex crest (the geometric vermilion line, on which the
annotated ls lies), up on the philtrum's skin. A colour detector of the vermilion border then
disagrees with the simulated truth by construction (docs/registration_ood.md, "Lips and eye corners").

Here the lip region is a closed polygon in MakeHuman UV space, found once on the base head:
  * a frontal depth map of the mouth (rays along -z, `[synth] lip_ridge_step_mm` apart);
  * its vertical-profile curvature after a Gaussian of `lip_ridge_sigma_mm`;
  * per column, the upper line is the most convex point in a window around the MakeHuman mask's
    upper border (`lip_ridge_window_mm`, at least `lip_ridge_slit_clearance_mm` from the slit), the
    lower line likewise around the mask's lower border (the mask only places the search);
  * each line is smoothed along x over `lip_line_smooth_mm` (the crest of a piecewise-flat mesh
    jumps between its edge rows from column to column);
  * the lines pass through the annotated vertices ls (x = 0, upper), li (x = 0, lower) and end at
    ch_l / ch_r; the left half is mirrored to the right (the base head is symmetric);
  * each point's uv is read from the ray hit, so the polygon is attached to the surface: on every
    subject (same uv, deformed mesh) the colour border passes through the same vertices ls, li, ch.
The lips' weight of a uv point is a ramp of its signed distance to the polygon over `lip_edge_mm`
(mm measured on the base head).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from .. import makehuman as mh
from ..errors import FacefitError
from .config import SynthConfig


@dataclass(frozen=True)
class VermilionLine:
    """The lip region's border on the base head.

    uv (k, 2) float: the closed polygon in MakeHuman uv (v up), ch_r -> upper line -> ch_l -> lower
    line (back to ch_r); points (k, 3) float mm: the same points on the base head;
    mm_per_uv: the base head's mm per uv unit along the polygon.
    """

    uv: np.ndarray
    points: np.ndarray
    mm_per_uv: float


def _landmark_base_vertices() -> dict[str, int]:
    from ..generic import load_generic_head

    head = load_generic_head()
    lm = head.points("landmarks")
    return {k: int(head.base_index[lm[k]]) for k in ("ls", "li", "sto", "ch_l", "ch_r")}


def _vertex_uv(n_vertices: int) -> np.ndarray:
    from .albedo import body_triangles

    tris, tri_uv = body_triangles()
    uv = np.zeros((n_vertices, 2))
    uv[tris.ravel()] = tri_uv.reshape(-1, 2)  # the lips are far from any uv seam
    return uv


def frontal_depth_map(vertices: np.ndarray, center: np.ndarray, half_width_mm: float, half_height_mm: float,
                      step_mm: float):
    """The mouth seen along -z: the scanner's skin surface (mouth cavity dropped, opening closed).

    vertices (19158, 3) base-mesh vertices mm; center (3,). Returns (xs (w,), ys (h,), depth (h, w) z
    or NaN, uv (h, w, 2) MakeHuman uv at the hit or NaN, part (h, w) int: scanner part, -1 no hit).
    """
    import open3d as o3d

    from .scanner import _scene_topology, scene_vertices

    tris, tri_uv, part, mouth = _scene_topology()
    skin = (part != 1) & (part != 2)
    tris, tri_uv, part = tris[skin], tri_uv[skin], part[skin]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(scene_vertices(vertices, mouth).astype(np.float32), tris.astype(np.uint32))
    xs = np.arange(-half_width_mm, half_width_mm + 1e-9, step_mm) + center[0]
    ys = np.arange(-half_height_mm, half_height_mm + 1e-9, step_mm) + center[1]
    X, Y = np.meshgrid(xs, ys)
    top = float(vertices[:, 2].max()) + 10.0
    rays = np.zeros(X.shape + (6,), np.float32)
    rays[..., 0], rays[..., 1], rays[..., 2], rays[..., 5] = X, Y, top, -1.0
    ans = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))
    t = ans["t_hit"].numpy()
    hit = np.isfinite(t)
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    buv = ans["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1 - buv[hit, 0] - buv[hit, 1], buv[hit, 0], buv[hit, 1]], 1)
    uv = np.full((len(t), 2), np.nan)
    uv[hit] = np.einsum("ij,ijk->ik", bary, tri_uv[prim[hit]])
    pk = np.full(len(t), -1)
    pk[hit] = part[prim[hit]]
    depth = np.where(hit, top - t, np.nan)
    return xs, ys, depth.reshape(X.shape), uv.reshape(X.shape + (2,)), pk.reshape(X.shape)


def profile_curvature(depth: np.ndarray, step_mm: float, sigma_mm: float) -> np.ndarray:
    """(h, w) curvature (1/mm) of each column's vertical profile z(y) of a depth map (h, w), positive
    where the surface bulges towards the viewer, after a Gaussian of sigma_mm (holes filled first)."""
    from scipy.ndimage import gaussian_filter

    z = np.where(np.isfinite(depth), depth, np.nanmin(depth))
    z = gaussian_filter(z, sigma_mm / step_mm)
    d1 = np.gradient(z, step_mm, axis=0)
    d2 = np.gradient(d1, step_mm, axis=0)
    return -d2 / (1.0 + d1 ** 2) ** 1.5


def _crossings(values: np.ndarray, level: float) -> np.ndarray:
    """Indices i where values (n,) crosses level between i and i + 1 (NaN never crosses)."""
    a, b = values[:-1] - level, values[1:] - level
    return np.flatnonzero(np.isfinite(a) & np.isfinite(b) & (a * b < 0))


def find_vermilion_line(vertices: np.ndarray, cfg: SynthConfig) -> VermilionLine:
    """The geometric vermilion line of a base-mesh head (19158, 3) mm, as described in the module doc."""
    lm = _landmark_base_vertices()
    V = np.asarray(vertices, np.float64)
    ch = V[lm["ch_l"]]
    sto = V[lm["sto"]]
    step = cfg.lip_ridge_step_mm
    center = np.array([0.0, sto[1], sto[2]])
    xs, ys, depth, uv, part = frontal_depth_map(V, center, abs(ch[0]) + 2.0, 18.0, step)
    from .albedo import sample_mask

    mask = np.full(depth.shape, np.nan)
    ok = np.isfinite(uv[..., 0])
    mask[ok] = sample_mask("lips", uv[ok])
    kv = profile_curvature(depth, step, cfg.lip_ridge_sigma_mm)
    inside_lo, outside_hi = cfg.lip_ridge_window_mm
    clear = cfg.lip_ridge_slit_clearance_mm
    # the lips' contact line per column: the fan that closes the opening, else the mask's middle
    fan = part == 3
    slit = np.full(len(xs), np.nan)
    has = fan.any(0)
    slit[has] = (np.where(fan, ys[:, None], 0.0).sum(0)[has] / fan.sum(0)[has])
    upper, lower = [], []
    for c in np.flatnonzero((xs > step / 2) & (xs < abs(ch[0]) - cfg.lip_ridge_corner_mm)):
        col_mask, col_k = mask[:, c], kv[:, c]
        cr = _crossings(col_mask, 0.5)
        s = slit[c] if np.isfinite(slit[c]) else sto[1]
        above, below = cr[ys[cr] > s], cr[ys[cr] < s]
        if not (len(above) and len(below)):
            continue
        for border, sign, out in ((ys[above.max()], 1.0, upper), (ys[below.min()], -1.0, lower)):
            # the window runs from inside_lo mm inside the mask's border to outside_hi mm outside it
            lo, hi = sorted((border - sign * inside_lo, border + sign * outside_hi))
            win = np.flatnonzero((ys >= lo) & (ys <= hi) & (np.abs(ys - s) >= clear) & np.isfinite(depth[:, c]))
            if not len(win):
                continue
            r = win[np.argmax(col_k[win])]
            if col_k[r] > 0:
                out.append((xs[c], ys[r]))
    if len(upper) < 3 or len(lower) < 3:
        raise FacefitError("no vermilion line found on the base head's lips: check [synth] lip_ridge_* and the assets")
    upper, lower = np.asarray(upper), np.asarray(lower)
    from scipy.ndimage import gaussian_filter1d

    sig = cfg.lip_line_smooth_mm / step
    # mirrored about x = 0 before smoothing, so the line stays level across the midline
    for line in (upper, lower):
        y = np.concatenate([line[::-1, 1], line[:, 1]])
        line[:, 1] = gaussian_filter1d(y, sig, mode="nearest")[len(line):]
    # one point per ridge sigma along x is enough for a line smoothed at a larger scale (keeps lip_weight fast)
    keep = max(1, int(round(cfg.lip_ridge_sigma_mm / step)))
    upper, lower = upper[::keep], lower[::keep]
    # through the annotated vertices: ls and li on the midline (the line's offset there fades out
    # over the first quarter of the half-width), ch at the ends
    ls, li = V[lm["ls"]], V[lm["li"]]
    fade = np.clip(1.0 - upper[:, 0] / (0.25 * abs(ch[0])), 0.0, 1.0)
    upper[:, 1] += fade * (ls[1] - np.interp(0.0, upper[:, 0], upper[:, 1]))
    fade = np.clip(1.0 - lower[:, 0] / (0.25 * abs(ch[0])), 0.0, 1.0)
    lower[:, 1] += fade * (li[1] - np.interp(0.0, lower[:, 0], lower[:, 1]))

    def surface(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """3D points and uv of the depth map's pixels nearest to (k, 2) (x, y)."""
        ci = np.clip(np.round((xy[:, 0] - xs[0]) / step).astype(int), 0, len(xs) - 1)
        ri = np.clip(np.round((xy[:, 1] - ys[0]) / step).astype(int), 0, len(ys) - 1)
        return np.stack([xs[ci], ys[ri], depth[ri, ci]], 1), uv[ri, ci]

    vuv = _vertex_uv(len(V))
    mirror = np.array([-1.0, 1.0])
    up_l, up_l_uv = surface(upper)
    up_r, up_r_uv = surface(upper[::-1] * mirror)
    lo_l, lo_l_uv = surface(lower)
    lo_r, lo_r_uv = surface(lower[::-1] * mirror)
    # ch_r -> upper right -> ls -> upper left -> ch_l -> lower left -> li -> lower right (closed)
    pts = np.concatenate([V[[lm["ch_r"]]], up_r, V[[lm["ls"]]], up_l, V[[lm["ch_l"]]], lo_l[::-1], V[[lm["li"]]],
                          lo_r[::-1]])
    puv = np.concatenate([vuv[[lm["ch_r"]]], up_r_uv, vuv[[lm["ls"]]], up_l_uv, vuv[[lm["ch_l"]]], lo_l_uv[::-1],
                          vuv[[lm["li"]]], lo_r_uv[::-1]])
    good = np.isfinite(puv).all(1) & np.isfinite(pts).all(1)
    pts, puv = pts[good], puv[good]
    d3 = np.linalg.norm(np.diff(pts, axis=0, append=pts[:1]), axis=1)
    duv = np.linalg.norm(np.diff(puv, axis=0, append=puv[:1]), axis=1)
    return VermilionLine(puv, pts, float(d3.sum() / max(duv.sum(), 1e-12)))


def base_head_cache_path(prefix: str, base_vertices: np.ndarray, settings: str) -> Path:
    """FACEFIT_HOME/cache/<prefix>_<key>: a result found once on the base head, keyed by its settings
    (a JSON text), the base head (base_vertices (n, 3) float) and facefit's version."""
    import hashlib
    import json

    import facefit

    from ..assets import facefit_home

    head_key = hashlib.sha256(np.ascontiguousarray(base_vertices, np.float64).tobytes()).hexdigest()
    key = hashlib.sha256(json.dumps([settings, head_key, facefit.__version__]).encode()).hexdigest()[:16]
    return facefit_home() / "cache" / f"{prefix}_{key}"


def _line_cache_path(base_vertices: np.ndarray, cfg: SynthConfig) -> Path:
    """FACEFIT_HOME/cache/vermilion_<key>: keyed by the [synth] settings, the base head and facefit's version."""
    import dataclasses
    import json

    return base_head_cache_path("vermilion", base_vertices, json.dumps(dataclasses.asdict(cfg), sort_keys=True,
                                                                      default=str))


@lru_cache(maxsize=4)
def _base_head_line(cfg: SynthConfig) -> VermilionLine:
    # finding the line costs about 1 s; every make-db worker and test process would pay it
    from ..array_cache import cached_arrays

    base = mh.load_base_mesh()["vertices"]

    def find() -> dict[str, np.ndarray]:
        line = find_vermilion_line(base, cfg)
        return {"uv": line.uv, "points": line.points, "mm_per_uv": np.array(line.mm_per_uv)}

    a = cached_arrays(_line_cache_path(base, cfg), ("uv", "points", "mm_per_uv"), find)
    return VermilionLine(a["uv"], a["points"], float(a["mm_per_uv"].reshape(-1)[0]))


def base_head_vermilion_line(cfg: SynthConfig) -> VermilionLine:
    """The base head's vermilion line (found once per process and configuration)."""
    return _base_head_line(cfg)


def signed_distance_uv(uv: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(n,) distance (uv units) of uv points (n, 2) to a closed polygon (k, 2), positive inside."""
    p = np.asarray(uv, np.float64)
    a = np.asarray(polygon, np.float64)
    b = np.roll(a, -1, axis=0)
    out = np.full(len(p), np.inf)
    inside = np.zeros(len(p), bool)
    for lo in range(0, len(p), 20000):  # bounded memory: (chunk, k) per step
        q = p[lo:lo + 20000, None, :]
        ab = b - a
        t = np.clip(((q - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-30), 0.0, 1.0)
        d = np.linalg.norm(q - (a + t[..., None] * ab), axis=-1).min(1)
        # even-odd rule on a ray towards +u
        ya, yb = a[:, 1], b[:, 1]
        cross = (ya > q[..., 1]) != (yb > q[..., 1])
        xint = a[:, 0] + (q[..., 1] - ya) * (b[:, 0] - a[:, 0]) / np.where(yb != ya, yb - ya, 1.0)
        inside[lo:lo + 20000] = (cross & (q[..., 0] < xint)).sum(1) % 2 == 1
        out[lo:lo + 20000] = d
    return np.where(inside, out, -out)


def lip_weight(uv: np.ndarray, cfg: SynthConfig) -> np.ndarray:
    """(n,) how much lip colour a skin point with MakeHuman uv (n, 2) gets, in [0, 1].

    [synth] lip_region "vermilion": a ramp over lip_edge_mm across the geometric vermilion line (0.5 on
    it); "makehuman_mask": MakeHuman's lips mask ramped over lip_mask_edges (the former simulation).
    """
    from .albedo import sample_mask

    uv = np.asarray(uv, np.float64)
    if cfg.lip_region == "makehuman_mask":
        lo, hi = cfg.lip_mask_edges
        return np.clip((sample_mask("lips", uv) - lo) / (hi - lo), 0.0, 1.0)
    line = base_head_vermilion_line(cfg)
    out = np.zeros(len(uv))
    margin = cfg.lip_edge_mm / line.mm_per_uv
    lo, hi = line.uv.min(0) - margin, line.uv.max(0) + margin
    near = np.flatnonzero(((uv >= lo) & (uv <= hi)).all(1))
    if len(near):
        d_mm = signed_distance_uv(uv[near], line.uv) * line.mm_per_uv
        out[near] = np.clip(0.5 + d_mm / cfg.lip_edge_mm, 0.0, 1.0)
    return out


def surface_samples(vertices: np.ndarray, tris: np.ndarray, tri_uv: np.ndarray, n: int):
    """Points on triangles (t, 3) of vertices (v, 3) on an n x n barycentric grid each, with their uv.

    tri_uv (t, 3, 2). Returns (points (t * k, 3), uv (t * k, 2)), k = n (n + 1) / 2.
    """
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = i + j <= n
    b1, b2 = i[keep] / n, j[keep] / n
    bary = np.stack([1 - b1 - b2, b1, b2], 1)  # (k, 3)
    pts = np.einsum("kc,tcd->tkd", bary, vertices[tris]).reshape(-1, 3)
    uv = np.einsum("kc,tcd->tkd", bary, tri_uv).reshape(-1, 2)
    return pts, uv


def colour_border_offsets(base_vertices: np.ndarray, weight, vertices: dict[str, int], radius_mm: float = 4.0,
                          grid: int = 24) -> dict[str, float]:
    """How far a painted region's border lies from named base-mesh vertices of a subject.

    base_vertices (19158, 3) mm (subject_base_vertices); weight: uv (n, 2) -> (n,) in [0, 1] (e.g.
    lip_weight); vertices {name: base vertex}. The body triangles within radius_mm of each vertex are
    sampled on a grid x grid barycentric grid; the border is where the weight crosses 0.5 (samples
    within 0.05 of it). Returns {name: mm from the vertex to the nearest border sample} and
    {name + "_lateral": mm by which weight >= 0.5 reaches beyond the vertex along x, away from the
    midline (+: beyond, -: short of it)}.
    """
    from .albedo import body_triangles

    tris, tri_uv = body_triangles()
    V = np.asarray(base_vertices, np.float64)
    out = {}
    for name, v in vertices.items():
        p = V[v]
        near = np.flatnonzero((np.linalg.norm(V[tris] - p, axis=2) < radius_mm).any(1))
        pts, uv = surface_samples(V, tris[near], tri_uv[near], grid)
        w = weight(uv)
        on = np.abs(w - 0.5) < 0.05
        out[name] = float(np.linalg.norm(pts[on] - p, axis=1).min()) if on.any() else float("inf")
        side = np.sign(p[0]) if abs(p[0]) > 1e-6 else 1.0
        inside = w >= 0.5
        reach = float((side * pts[inside, 0]).max()) if inside.any() else -np.inf
        out[name + "_lateral"] = reach - side * p[0]
    return out


def lip_border_offsets(base_vertices: np.ndarray, cfg: SynthConfig, radius_mm: float = 4.0,
                       grid: int = 24) -> dict[str, float]:
    """colour_border_offsets of the lips' colour (lip_weight) at the annotated ls, li, ch_l, ch_r."""
    lm = _landmark_base_vertices()
    out = colour_border_offsets(base_vertices, lambda uv: lip_weight(uv, cfg),
                                {k: lm[k] for k in ("ls", "li", "ch_l", "ch_r")}, radius_mm, grid)
    return {k: v for k, v in out.items() if not k.endswith("_lateral") or k.startswith("ch")}
