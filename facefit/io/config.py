"""Typed section [io] of the configuration (light: no numpy)."""
from __future__ import annotations

from dataclasses import dataclass

from ..config import Section, spec


@dataclass(frozen=True)
class IoConfig(Section):
    """[io]: units detection and the number formats of text writers."""

    head_extent_min_mm: float = spec(range=(0.0, None))
    head_extent_max_mm: float = spec(range=(0.0, None))
    extent_percentile: float = spec(range=(0.0, 49.0))
    check_given_units: bool = spec()
    coordinate_decimals_mm: int = spec(range=(0, 12))
    uv_decimals: int = spec(range=(1, 12))
    color_decimals: int = spec(range=(1, 12))
    landmark_same_position_tol: float = spec(range=(0.0, None))
