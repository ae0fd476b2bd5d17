"""Typed configuration sections of the ear textures ([texture.ears]) and morphing ([morph]).

Light module (no numpy): facefit.config.SECTION_CLASSES names these classes so that a bad value is
refused when the configuration is read. Values live in facefit/data/default.toml only.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..config import Section, spec


@dataclass(frozen=True)
class EarConfig(Section):
    """[texture.ears]: the 2D ear fit (paper section 6.3, Eq. 16-19) and the choice of ear texture."""

    axis_points: tuple[str, ...] = spec(doc="the paper's P2, P7: the vertical axis (rotation and s_v)")
    width_point: str = spec(doc="the paper's P5: the back of the ear (s_u, the centre)")
    front_points: tuple[str, ...] = spec(doc="the paper's P_l, P_g: their midpoint P^m is the ear's front")
    mu_fraction: float = spec(range=(1e-4, 1.0), doc="Eq. 18's mu as a fraction of the reference ear's diagonal")
    local_adaptation: str = spec(choices=("interpolate", "paper", "none"))
    reference_mesh: str = spec(choices=("generic", "fit"))
    map_margin_mm: float = spec(range=(0.0, 200.0))
    map_degree: int = spec(range=(1, 2))
    map_min_points: int = spec(range=(10, None))
    uv_jump: float = spec(range=(1e-4, 1.0))
    crop_margin_px: int = spec(range=(0, 1000))
    min_image_px: int = spec(range=(8, 8192))
    min_seen_fraction: float = spec(range=(0.0, 1.0))
    min_view_cos: float = spec(range=(0.0, 1.0))
    skin_landmarks: tuple[str, ...] = spec()
    skin_ring_mm: float = spec(range=(1.0, 200.0))
    skin_max_sigma: float = spec(range=(0.5, 100.0))
    skin_min_sd: float = spec(range=(0.0, 100.0))
    tone_min_pixels: int = spec(range=(1, None))
    fallback: str = spec(choices=("mirror", "skin"))
    skin_image_px: int = spec(range=(8, 4096))
    ao_rays: int = spec(range=(0, 1024))
    ao_strength: float = spec(range=(0.0, 1.0))
    ao_max_mm: float = spec(range=(0.1, 1000.0))
    default_skin: tuple[int, ...] = spec(range=(0, 255))
    inpaint_radius_px: float = spec(range=(0.0, 100.0))


@dataclass(frozen=True)
class MorphConfig(Section):
    """[morph]: frames between two heads."""

    render_size: int = spec(range=(32, 4096))
    render_views: tuple[str, ...] = spec()
    gif_frame_ms: int = spec(range=(10, 10000))
    texture_size: tuple[int, ...] = spec()
    grey: tuple[float, ...] = spec()
    video: str = spec(choices=("gif", "mp4", "both"))
    mp4_fps: float = spec(range=(1.0, 120.0))
