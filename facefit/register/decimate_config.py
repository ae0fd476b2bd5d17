"""Typed section [scan_resolution] (light: no numpy): how `fit_scan` treats scans of millions of vertices."""
from __future__ import annotations

from dataclasses import dataclass

from ..config import Section, spec


@dataclass(frozen=True)
class ScanResolutionConfig(Section):
    """[scan_resolution]: register/decimate.py."""

    max_vertices: int = spec(range=(1000, None), doc="scans with more vertices are fitted on a decimated copy")
    target_vertices: int = spec(range=(1000, None), doc="about this many vertices in the decimated copy")
    quadric: bool = spec(doc="after the clustering, fast-simplification (quadric) down to target_vertices")
    reach_cells: float = spec(range=(0.0, 4.0), doc="full-resolution closest points are searched this many cells around each vertex")
