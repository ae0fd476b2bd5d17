"""Typed sections [register.hair] (hair found before the shape prior's later rounds) and [register.noise]
(the scan's own noise in report.json). Light: no numpy."""
from __future__ import annotations

from dataclasses import dataclass

from ..config import Section, spec


@dataclass(frozen=True)
class HairConfig(Section):
    """[register.hair]: hair (and clothing) under the scalp zone found from colour and roughness
    (register/hair.py), down-weighted in the shape prior's later rounds and left unbound in the local step."""

    enabled: bool = spec()
    detect_round: int = spec(range=(0, 20))
    prior_weight: float = spec(range=(0.0, 1.0))
    colour_prior_weight: float = spec(range=(0.0, 1.0))
    rough_share: float = spec(range=(0.0, 1.0))
    unbind: bool = spec()
    colour: bool = spec()
    reach_mm: float = spec(range=(1.0, 200.0))
    neighbours: int = spec(range=(10, 200))
    rough_ratio: float = spec(range=(1.0, 100.0))
    rough_min_mm: float = spec(range=(0.0, 10.0))
    min_rough_vertices: int = spec(range=(0, 100000))
    face_reach_mm: float = spec(range=(0.1, 50.0))
    smooth_passes: int = spec(range=(0, 20))


@dataclass(frozen=True)
class NoiseConfig(Section):
    """[register.noise]: the scan's noise estimated from its own points over the face (register/roughness.py)."""

    enabled: bool = spec()
    neighbours: int = spec(range=(10, 200))
    max_points: int = spec(range=(10, 1000000))
    face_reach_mm: float = spec(range=(0.1, 100.0))
    check_neighbours: int = spec(range=(0, 199))
    upper_bound_ratio: float = spec(range=(1.0, 100.0))
