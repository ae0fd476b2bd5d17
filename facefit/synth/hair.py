"""Hair with volume for the scanner simulation: a shell some millimetres thick over the scalp, in place of
the bathing cap, so that a benchmark has scans whose skull (the truth head) lies under the hair's surface.

A share of subjects ([synth] hair_volume_share) gets it. Their scalp above the hairline (the cap's edge
plane: cap_front_mm above the eyes at the front, tilting down by cap_tilt_deg towards the back) is pushed
out along its normals by a thickness drawn from hair_volume_mm, thinning to nothing over hair_volume_ramp_mm
above the hairline and near the ears, with smooth clumps (hair_volume_clumps). The scanner then paints those
points in the hair's colour, loses a share of them in patches ([scanner] hair_volume_dropout) and adds the
strands' roughness as extra range noise ([scanner] hair_roughness_mm). Own random stream: subjects without
hair volume keep every parameter they had.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np


def hair_volume_params(index: int, seed: int, cfg: dict) -> dict:
    """The hair-volume parameters of subject (seed, index) from the [synth] dict cfg: {} for a subject
    without hair volume (a share 1 - hair_volume_share), else hair_volume_mm (thickness over the crown),
    hair_volume_ramp_mm (thinning above the hairline), hair_volume_color (RGB 0..1), hair_volume_seed."""
    rng = np.random.default_rng([int(seed), int(index), 7004])
    u = rng.random()
    thick = rng.uniform(*cfg["hair_volume_mm"])
    ramp = rng.uniform(*cfg["hair_volume_ramp_mm"])
    colours = np.asarray(cfg["hair_volume_colors"], np.float64)
    colour = colours[rng.integers(len(colours))] * rng.uniform(0.85, 1.15)
    hseed = int(rng.integers(2**31))
    if u >= float(cfg["hair_volume_share"]):
        return {}
    return {"hair_volume_mm": round(float(thick), 2), "hair_volume_ramp_mm": round(float(ramp), 2),
            "hair_volume_color": [round(float(c), 4) for c in np.clip(colour, 0, 1)], "hair_volume_seed": hseed}


def has_hair_volume(params: dict) -> bool:
    """Whether a subject's parameters carry hair with volume (hair_volume_params)."""
    return float(params.get("hair_volume_mm", 0.0)) > 0.0


def hairline_height(points: np.ndarray, eyes: np.ndarray, params: dict) -> np.ndarray:
    """(n,) height (mm) of subject-frame points (n, 3) above the hairline plane (the cap's edge plane of
    albedo.cap_hair_masks; eyes (2, 3) the eyeball centres): > 0 under the hair."""
    rel = points - eyes.mean(0)
    edge = params["cap_front_mm"] + np.tan(np.radians(params["cap_tilt_deg"])) * rel[:, 2]
    return rel[:, 1] - edge


@lru_cache(maxsize=1)
def _ear_base_vertices() -> np.ndarray:
    """The base-mesh vertices under the generic head's ears (both sides), (k,) int."""
    from ..generic import load_generic_head

    head = load_generic_head()
    ears = np.concatenate([head.ear_vertices("l"), head.ear_vertices("r")])
    return np.unique(head.weights[ears].indices)


def hair_thickness(points: np.ndarray, eyes: np.ndarray, params: dict, ear_points: np.ndarray,
                   clumps: float, ear_clear_mm: float) -> np.ndarray:
    """(n,) hair thickness (mm) at subject-frame scalp points (n, 3): hair_volume_mm over the crown, a
    smooth ramp to 0 over hair_volume_ramp_mm above the hairline, to 0 within ear_clear_mm of the ears
    (ear_points (k, 3)), times 1 + clumps * a smooth random field (wavelength 40 mm). 0 below the hairline."""
    from scipy.spatial import cKDTree

    from .albedo import smooth_field

    h = hairline_height(points, eyes, params)
    ramp = np.clip(h / float(params["hair_volume_ramp_mm"]), 0.0, 1.0)
    ramp = ramp * ramp * (3 - 2 * ramp)  # smoothstep: the shell meets the forehead without a step
    d_ear, _ = cKDTree(ear_points).query(points)
    ear = np.clip(d_ear / max(ear_clear_mm, 1e-9), 0.0, 1.0)
    ear = ear * ear * (3 - 2 * ear)
    field = smooth_field(points, np.random.default_rng(int(params["hair_volume_seed"])), wavelength_mm=40.0)
    var = np.clip(1.0 + clumps * np.clip(field, -1.5, 1.5), 0.2, None)
    return float(params["hair_volume_mm"]) * ramp * ear * var


def hair_volume_vertices(base_vertices: np.ndarray, tris: np.ndarray, eyes: np.ndarray, params: dict,
                         clumps: float, ear_clear_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The subject's scene vertices (n, 3) with the scalp pushed out along its vertex normals (of the skin
    triangles tris (t, 3)) by hair_thickness; (vertices (n, 3), thickness (n,) mm). Unchanged (thickness 0)
    for a subject without hair volume."""
    from ..mesh import vertex_normals

    V = np.asarray(base_vertices, np.float64)
    t = np.zeros(len(V))
    if not has_hair_volume(params):
        return V.copy(), t
    used = np.zeros(len(V), bool)
    used[tris.ravel()] = True
    cand = np.flatnonzero(used & (hairline_height(V, eyes, params) > 0))
    ears = _ear_base_vertices()
    ears = ears[ears < len(V)]
    t[cand] = hair_thickness(V[cand], eyes, params, V[ears], clumps, ear_clear_mm)
    n = vertex_normals(V, tris)
    return V + t[:, None] * n, t
