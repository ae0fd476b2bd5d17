"""A scan's own roughness at its sample spacing: the residual of local quadric fits.

Around a scan point, its k nearest scan points are fitted by a quadric height field over their tangent
plane (z = a x^2 + b xy + c y^2 + d x + e y + f, least squares, in the frame of the neighbourhood's
principal axes). A smooth surface is a quadric at that scale, so the residual is the scan's noise along
the surface normal; over hair (strands: range noise of a millimetre) it is several times skin's. Used
twice: the scan's noise over the face (report.json `scan_noise`, the figure the scan-to-fit distance is
compared with: `scan_noise_mm`), and hair found from roughness (register/hair.py).

On a coarse faceted or decimated mesh the neighbourhood spans several facets (james: 4.3 mm) and the
residual then holds the surface's own departure from a quadric at that scale: an upper bound on the
noise, not the noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
    the local quadric RMS (local_quadric_rms), median_abs_mm the median distance such noise puts a point
    off the surface (MEDIAN_ABS_PER_SD x sigma: what a scan-to-fit median is compared with), points the
    sample size, neighbours k, spacing_mm the scan's median edge."""

    sigma_mm: float
    median_abs_mm: float
    points: int
    neighbours: int
    spacing_mm: float

    def report(self) -> dict:
        return {"sigma_mm": round(self.sigma_mm, 4), "median_abs_mm": round(self.median_abs_mm, 4),
                "points": self.points, "neighbours": self.neighbours, "spacing_mm": round(self.spacing_mm, 3)}


def estimate_noise(points: np.ndarray, queries: np.ndarray, k: int, spacing_mm: float, max_queries: int,
                   tree=None) -> NoiseEstimate:
    """The noise of a scan with points (n, 3) over the region of the scan points queries (q, 3) (the face):
    at most max_queries of them (an even subsample, deterministic), each with its k nearest neighbours."""
    q = np.asarray(queries, np.float64).reshape(-1, 3)
    if len(q) > max_queries:
        q = q[np.linspace(0, len(q) - 1, max_queries).astype(np.int64)]
    rms = local_quadric_rms(points, q, k, tree=tree)
    rms = rms[np.isfinite(rms)]
    # the median of a chi with k - 6 degrees of freedom is a little below its RMS: undone for Gaussian noise
    # (the chi-square median through scipy.special: scipy.stats costs half a second of import)
    from scipy.special import gammaincinv

    dof = max(int(k) - 6, 1)
    chi2_median = 2.0 * float(gammaincinv(dof / 2.0, 0.5))
    sigma = float(np.median(rms)) / np.sqrt(chi2_median / dof) if len(rms) else float("nan")
    return NoiseEstimate(sigma, MEDIAN_ABS_PER_SD * sigma, int(len(rms)), int(k), float(spacing_mm))
