"""Subregion shape blending (paper Eq. 13, as DESIGN.md reads its misprint):

    v_j' = v_j + sum_F w_F(j) (v_k^F' - v_k^F),   w_F(j) = exp(-||v_j - v_k^F|| / beta)

for every head vertex j outside region F, v_k^F the vertex of F nearest to v_j on the undeformed
generic head (found once, offline), v_k^F' - v_k^F its synthesised displacement; vertices of F take
their own displacement. Beyond the paper, weights below `cutoff` taper to exactly 0
(w' = (w - cutoff) / (1 - cutoff), clipped), so the head outside a feature's blend zone keeps its
shape to the bit: an edited person stays that person there.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RegionBlend:
    """Eq. 13's offline part for one region: nearest (n,) int, the index into the region's vertices of
    each head vertex's nearest region vertex (its own position for region vertices); weight (n,)
    float in [0, 1], 1 on the region."""

    nearest: np.ndarray
    weight: np.ndarray

    @property
    def zone(self) -> np.ndarray:
        """(n,) bool: the vertices this region's edit moves (the region and its blend zone)."""
        return self.weight > 0


def region_blend(vertices: np.ndarray, region: np.ndarray, beta: float, cutoff: float) -> RegionBlend:
    """The blend of one region: vertices (n, 3) of the undeformed generic head, region (n_F,) int."""
    from scipy.spatial import cKDTree

    d, k = cKDTree(vertices[region]).query(vertices)
    w = np.exp(-d / beta)
    if cutoff > 0:
        w = np.clip((w - cutoff) / (1.0 - cutoff), 0.0, 1.0)
    w[region] = 1.0
    k[region] = np.arange(len(region))
    return RegionBlend(k.astype(np.int64), w)


def blend_displacement(n_vertices: int, blends: dict[str, RegionBlend], displacements: dict[str, np.ndarray]) -> np.ndarray:
    """(n, 3) head displacement from region displacements {F: (n_F, 3)} (Eq. 13's sum over F)."""
    D = np.zeros((n_vertices, 3))
    for name, dF in displacements.items():
        b = blends[name]
        D += b.weight[:, None] * dF[b.nearest]
    return D
