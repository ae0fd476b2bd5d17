"""The [texture] configuration section (a light module: no numpy)."""
from __future__ import annotations

from dataclasses import dataclass

from ..config import Section, spec


@dataclass(frozen=True)
class TextureConfig(Section):
    """[texture]: the cylindrical full-head texture (paper section 6). Values in facefit/data/default.toml."""

    width: int = spec(range=(16, 16384), doc="texture width in texels (u = longitude)")
    height: int = spec(range=(16, 16384), doc="texture height in texels (v = height)")
    v_margin: float = spec(range=(0.0, 0.2), doc="share of the height left free above and below the head")
    eta: float = spec(range=(1.5, 3.0), doc="cap/hair removal: unbind colours this many standard deviations off the forehead's")
    sigma_floor: float = spec(range=(0.0, 1.0), doc="least standard deviation of the forehead's log colour")
    shading_sigma: float = spec(range=(0.0, 2.0), doc="log-brightness spread allowed for shading")
    forehead_low_mm: float = spec(range=(-50.0, 100.0))
    forehead_high_mm: float = spec(range=(-50.0, 150.0))
    forehead_half_width_mm: float = spec(range=(1.0, 100.0))
    forehead_min_vertices: int = spec(range=(3, None))
    scalp_above_brows_mm: float = spec(range=(-50.0, 100.0))
    scalp_behind_tragion_mm: float = spec(range=(-100.0, 100.0))
    scalp_lateral_of_eyes_mm: float = spec(range=(-50.0, 100.0))
    neck_below_chin_mm: float = spec(range=(0.0, 500.0))
    scalp_opening_texels: int = spec(range=(0, 32))
    detail_max_std: float = spec(range=(0.0, 1.0))
    cap_margin_texels: int = spec(range=(0, 64))
    cap_island_rounds: int = spec(range=(0, 16))
    lookup_max_mm: float = spec(range=(0.0, 100.0))
    seen_erosion_texels: int = spec(range=(0, 32))
    eye_lookup_mm: float = spec(range=(0.0, 100.0))
    eye_chart: bool = spec(doc="each closed eye socket gets a texture of its own (facefit.texture.eyes)")
    eye_chart_px_per_mm: float = spec(range=(0.5, 64.0))
    eye_chart_reach_mm: float = spec(range=(1.0, 200.0))
    eye_chart_min_seen: float = spec(range=(0.0, 1.0))
    vertex_blur_px: float = spec(range=(0.0, 20.0))
    smooth_unseen_iterations: int = spec(range=(0, 1000))
    tone_rounds: float = spec(range=(0.0, None))
    detail: bool = spec()
    detail_sigma_texels: float = spec(range=(0.5, 64.0))
    detail_patch_texels: int = spec(range=(8, 512))
    detail_gain: float = spec(range=(0.0, 4.0))
    detail_seed: int = spec(range=(0, None))
    blend: bool = spec()
    blend_coarse: int = spec(range=(1, 16))
    blend_band_texels: int = spec(range=(0, 10000))
    blend_decay_texels: float = spec(range=(1.0, None))
    blend_feather_texels: float = spec(range=(0.0, 64.0))
    missing_image: str = spec(choices=("error", "grey"))
    grey: float = spec(range=(0.0, 1.0))
