"""The simulated eyes' palpebral fissure: the skin inside the lid margins (the caruncle at the inner
corner, the lids' inner rims) painted pink, so that the fissure's colour reaches the canthus.

On MakeHuman's mesh the visible eyeball ends 2.6-3.1 mm lateral of the inner canthus (the annotated
en, where the upper and lower lid margins meet); between them lies the caruncle, which the former
simulation painted as lid skin. A colour detector then found the fissure's end at the sclera, 3-4 mm
from en. Here the fissure is, per eye, the closed polygon in MakeHuman uv through the lid margin
vertices (the head vertices within `[annotation] lash_root_mm` of the eyelash helpers, as
tools/annotate_generic.py finds en and ex): their convex hull in uv (the fissure is an almond; the
margins are two rows, the lash line and the inner rim); body skin inside it takes `[synth] caruncle_tint`, ramped over `caruncle_edge_mm`. The
polygon's corners are the margins' ends, so the pink ends at en and ex on every subject.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from .. import makehuman as mh
from .config import SynthConfig


def find_fissure_polygons(base: np.ndarray, lash_root_mm: float) -> tuple[tuple[np.ndarray, float], ...]:
    """Per eye (subject's left, right): (the fissure polygon's uv (k, 2), the base head's mm per uv unit
    along it), from the lid margins of the base head (base (19158, 3) float mm: MakeHuman's base mesh)."""
    from scipy.spatial import ConvexHull, cKDTree

    from .albedo import body_triangles

    groups = mh.vertex_groups()
    tris, tri_uv = body_triangles()
    skin = np.unique(tris)
    tree = cKDTree(base[skin])
    out = []
    for side in ("l", "r"):
        margin = []
        for helper in (f"helper-{side}-eyelashes-2", f"helper-{side}-eyelashes-1"):  # upper, lower lid
            d, j = tree.query(base[groups[helper]])
            margin.append(skin[j[d < lash_root_mm]])
        m = np.unique(np.concatenate(margin))
        # a vertex on a uv seam has a corner on another island: take each one's corner nearest the
        # margins' median uv (the face's island)
        t, c = np.nonzero(np.isin(tris, m))
        corner_v, corner_uv = tris[t, c], tri_uv[t, c]
        med = np.median(corner_uv, axis=0)
        best = np.full(len(base), np.inf)
        uv = np.zeros((len(base), 2))
        d = np.linalg.norm(corner_uv - med, axis=1)
        for v, q, dd in zip(corner_v, corner_uv, d):
            if dd < best[v]:
                best[v], uv[v] = dd, q
        # the fissure is convex in uv (an almond): the hull of the margins (two rows of vertices, the
        # lash line and the inner rim, lie on it or inside), its medial and lateral ends en and ex
        hull = ConvexHull(uv[m])
        ring = m[hull.vertices]
        d3 = np.linalg.norm(np.diff(base[ring], axis=0, append=base[ring[:1]]), axis=1).sum()
        duv = np.linalg.norm(np.diff(uv[ring], axis=0, append=uv[ring[:1]]), axis=1).sum()
        out.append((uv[ring], float(d3 / max(duv, 1e-12))))
    return tuple(out)


def _polygons_cache_path(base: np.ndarray, lash_root_mm: float):
    """FACEFIT_HOME/cache/fissure_<key>: keyed as the lip outline is (vermilion.base_head_cache_path)."""
    import json

    from .vermilion import base_head_cache_path

    return base_head_cache_path("fissure", base, json.dumps({"lash_root_mm": float(lash_root_mm)}, sort_keys=True))


@lru_cache(maxsize=2)
def fissure_polygons(lash_root_mm: float) -> tuple[tuple[np.ndarray, float], ...]:
    """find_fissure_polygons on MakeHuman's base head, once per process and cached on disk (the search
    costs 0.34 s, which every make-db worker and test process would pay)."""
    from ..array_cache import cached_arrays

    base = mh.load_base_mesh()["vertices"]
    names = ("uv_l", "mm_per_uv_l", "uv_r", "mm_per_uv_r")

    def find() -> dict[str, np.ndarray]:
        (uv_l, k_l), (uv_r, k_r) = find_fissure_polygons(base, lash_root_mm)
        return dict(zip(names, (uv_l, np.array(k_l), uv_r, np.array(k_r))))

    a = cached_arrays(_polygons_cache_path(base, lash_root_mm), names, find)
    return tuple((a[f"uv_{s}"], float(a[f"mm_per_uv_{s}"].reshape(-1)[0])) for s in ("l", "r"))


def caruncle_weight(uv: np.ndarray, cfg: SynthConfig, lash_root_mm: float) -> np.ndarray:
    """(n,) how much caruncle colour a skin point with MakeHuman uv (n, 2) gets, in [0, 1]: a ramp over
    cfg.caruncle_edge_mm across the fissure polygon (0.5 on it; 0 everywhere when the edge is 0).
    lash_root_mm: the lid-margin rule's distance ([annotation] lash_root_mm)."""
    from .vermilion import signed_distance_uv

    uv = np.asarray(uv, np.float64)
    out = np.zeros(len(uv))
    if cfg.caruncle_edge_mm <= 0:
        return out
    for poly, mm_per_uv in fissure_polygons(float(lash_root_mm)):
        margin = cfg.caruncle_edge_mm / mm_per_uv
        lo, hi = poly.min(0) - margin, poly.max(0) + margin
        near = np.flatnonzero(((uv >= lo) & (uv <= hi)).all(1))
        if len(near):
            d_mm = signed_distance_uv(uv[near], poly) * mm_per_uv
            out[near] = np.maximum(out[near], np.clip(0.5 + d_mm / cfg.caruncle_edge_mm, 0.0, 1.0))
    return out
