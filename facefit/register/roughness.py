"""A scan's own roughness at its sample spacing: the residual of local quadric fits.

Around a scan point, its k nearest scan points are fitted by a quadric height field over their tangent
plane (z = a x^2 + b xy + c y^2 + d x + e y + f, least squares, in the frame of the neighbourhood's
principal axes). A smooth surface is a quadric at that scale, so the residual is the scan's noise along
the surface normal; over hair (strands: range noise of a millimetre) it is several times skin's. Used
twice: the scan's noise over the face (report.json `scan_noise`, the figure the scan-to-fit distance is
compared with: `scan_noise_mm`), and hair found from roughness (register/hair.py).

On a coarse faceted or decimated mesh the neighbourhood spans several facets (james: 4.3 mm) and the
residual then holds the surface's own departure from a quadric at that scale: an upper bound on the
noise, not the noise. That is told by fitting twice, with fewer neighbours as well: noise gives the same
sigma at either size, the surface's shape a residual that grows with the neighbourhood (NoiseEstimate.
upper_bound).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..threads import by_halves

# a Gaussian's median absolute value is this times its sd
MEDIAN_ABS_PER_SD = 0.6744897501960817


def local_quadric_rms(points: np.ndarray, queries: np.ndarray, k: int, tree=None) -> np.ndarray:
    """(q,) RMS residual (mm, corrected for the 6 fitted parameters) of the quadric height field fitted to
    the k nearest points (of points (n, 3)) of each query (q, 3). tree: a scipy cKDTree over points, when
    the caller has one. k must be at least 10 (a quadric has 6 parameters)."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64)
    queries = np.asarray(queries, np.float64).reshape(-1, 3)
    k = int(min(k, len(points)))
    if k < 10 or not len(queries):
        return np.full(len(queries), np.nan)
    tree = tree if tree is not None else cKDTree(points)
    # each query's fit is its own: the halves on two cores give the same figures
    return by_halves(lambda q: _quadric_rms(points, q, k, tree), queries)


def _quadric_rms(points: np.ndarray, queries: np.ndarray, k: int, tree) -> np.ndarray:
    """local_quadric_rms of queries (q, 3) with tree made and k checked."""
    _, nb = tree.query(queries, k)
    P = points[nb]                                           # (q, k, 3)
    P = P - P.mean(1, keepdims=True)
    C = np.einsum("qki,qkj->qij", P, P)
    _, vec = np.linalg.eigh(C)                               # ascending: the last axis is the normal's
    L = np.einsum("qki,qij->qkj", P, vec)                    # (q, k, 3) in the principal frame
    x, y, z = L[..., 2], L[..., 1], L[..., 0]
    A = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], -1)  # (q, k, 6)
    scale = np.maximum(np.abs(A).max(1, keepdims=True), 1e-12)    # columns of like size: a stable solve
    As = A / scale
    M = np.einsum("qki,qkj->qij", As, As) + 1e-9 * np.eye(6)
    rhs = np.einsum("qki,qk->qi", As, z)
    coef = np.linalg.solve(M, rhs[..., None])[..., 0]
    r = z - np.einsum("qki,qi->qk", As, coef)
    return np.sqrt((r * r).sum(1) / (k - 6))


@dataclass(frozen=True)
class NoiseEstimate:
    """A scan's noise along its normal from its own points: sigma_mm the median over the sampled points of
    the local quadric RMS (local_quadric_rms) with `neighbours` points each, median_abs_mm the median
    distance such noise puts a point off the surface (MEDIAN_ABS_PER_SD x sigma: what a scan-to-fit median
    is compared with), points the sample size, spacing_mm the scan's median edge. check_sigma_mm: the same
    with check_neighbours (fewer) points; scale_ratio = sigma_mm / check_sigma_mm. Noise does not depend
    on the neighbourhood's size (ratio about 1); the surface's own departure from a quadric, or its facets,
    grows with it (1.45-1.95 from 12 to 24 points): upper_bound is True when the ratio exceeds the limit,
    and the figures are then bounds on the noise, not a measurement of it."""

    sigma_mm: float
    median_abs_mm: float
    points: int
    neighbours: int
    spacing_mm: float
    check_sigma_mm: float = float("nan")
    check_neighbours: int = 0
    upper_bound: bool = False

    @property
    def scale_ratio(self) -> float:
        return self.sigma_mm / self.check_sigma_mm if self.check_sigma_mm > 0 else float("nan")

    @property
    def bound_mm(self) -> float:
        """The tighter upper bound on sigma: the smaller of the two neighbourhoods' estimates."""
        return float(np.nanmin([self.sigma_mm, self.check_sigma_mm]))

    def report(self) -> dict:
        """report.json's figures: sigma_mm and median_abs_mm for a measurement; for an upper bound
        sigma_at_most_mm and median_abs_at_most_mm (the tighter bound) and a note, never a figure
        that reads as a measurement."""
        out = {"points": self.points, "neighbours": self.neighbours, "spacing_mm": round(self.spacing_mm, 3),
               "upper_bound": bool(self.upper_bound)}
        if self.check_neighbours:
            ratio = self.scale_ratio
            out.update(check_neighbours=self.check_neighbours,
                       scale_ratio=round(ratio, 3) if np.isfinite(ratio) else None)
        if not self.upper_bound:
            return {"sigma_mm": round(self.sigma_mm, 4), "median_abs_mm": round(self.median_abs_mm, 4), **out}
        b = self.bound_mm
        note = (f"the residual grows {self.scale_ratio:.2f}x from {self.check_neighbours} to {self.neighbours} "
                f"neighbours (noise would not): at this spacing ({self.spacing_mm:.2f} mm) it holds the surface's "
                "own shape or facets, so the noise is at most this")
        return {"sigma_at_most_mm": round(b, 4), "median_abs_at_most_mm": round(MEDIAN_ABS_PER_SD * b, 4),
                **out, "note": note}


def _sigma_from_rms(rms: np.ndarray, k: int) -> float:
    """sigma (mm) from the per-point quadric RMS values rms (q,) with k neighbours each: their median
    with the chi's median undone for k - 6 degrees of freedom (Gaussian noise), nan when empty."""
    rms = rms[np.isfinite(rms)]
    if not len(rms):
        return float("nan")
    # (the chi-square median through scipy.special: scipy.stats costs half a second of import)
    from scipy.special import gammaincinv

    dof = max(int(k) - 6, 1)
    chi2_median = 2.0 * float(gammaincinv(dof / 2.0, 0.5))
    return float(np.median(rms) / np.sqrt(chi2_median / dof))


def estimate_noise(points: np.ndarray, queries: np.ndarray, k: int, spacing_mm: float, max_queries: int,
                   tree=None, check_k: int = 0, bound_ratio: float = float("inf")) -> NoiseEstimate:
    """The noise of a scan with points (n, 3) over the region of the scan points queries (q, 3) (the face):
    at most max_queries of them (an even subsample, deterministic), each with its k nearest neighbours;
    with check_k (>= 10, < k) also with check_k neighbours, and the estimate an upper bound when it
    grows by more than bound_ratio from check_k to k neighbours (NoiseEstimate)."""
    q = np.asarray(queries, np.float64).reshape(-1, 3)
    if len(q) > max_queries:
        q = q[np.linspace(0, len(q) - 1, max_queries).astype(np.int64)]
    rms = local_quadric_rms(points, q, k, tree=tree)
    sigma = _sigma_from_rms(rms, k)
    n = int(np.isfinite(rms).sum())
    if not (10 <= check_k < k):
        return NoiseEstimate(sigma, MEDIAN_ABS_PER_SD * sigma, n, int(k), float(spacing_mm))
    check = _sigma_from_rms(local_quadric_rms(points, q, check_k, tree=tree), check_k)
    bound = bool(check > 0 and sigma / check > bound_ratio)
    return NoiseEstimate(sigma, MEDIAN_ABS_PER_SD * sigma, n, int(k), float(spacing_mm), check, int(check_k), bound)
