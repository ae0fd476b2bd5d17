"""RBF warp of the generic head (registration step 4, paper Eq. 1-4): the displacements of the
source feature points s_j to the target feature points t_j are interpolated over every vertex."""
from __future__ import annotations

import numpy as np

from ..errors import FacefitError
from ..rbf import RBFInterpolator, rbf_from_config


def rbf_warp(vertices: np.ndarray, source: np.ndarray, target: np.ndarray, rbf_cfg=None,
             names: list[str] | None = None, affine: bool | None = None) -> tuple[np.ndarray, RBFInterpolator]:
    """vertices (n, 3) + f(vertices), f the RBF with f(s_j) = t_j - s_j (Eq. 3); rbf_cfg the [rbf]
    section (RBFConfig; None: the configuration's), affine (when given) replacing its affine switch.

    source, target (k, 3) float. Returns (warped vertices (n, 3), the fitted RBFInterpolator).
    Duplicate or coplanar source points raise FacefitError (naming the points when names are given)."""
    source = np.asarray(source, np.float64).reshape(-1, 3)
    target = np.asarray(target, np.float64).reshape(-1, 3)
    if len(source) != len(target):
        raise FacefitError(f"RBF warp got {len(source)} source but {len(target)} target points: pair them")
    if not np.isfinite(target).all():
        bad = np.nonzero(~np.isfinite(target).all(1))[0]
        which = [names[i] for i in bad] if names else bad.tolist()
        raise FacefitError(f"feature points {which[:5]} are NaN: fix or drop them in the landmark file")
    # two target points at one spot would fold the head: the warp cannot be one-to-one
    from scipy.spatial import cKDTree

    d, j = cKDTree(target).query(target, k=2) if len(target) > 1 else (np.full((1, 2), np.inf), None)
    if len(target) > 1 and d[:, 1].min() < 1e-6:
        i = int(d[:, 1].argmin())
        k = int(j[i, 1])
        which = (names[i], names[k]) if names else (i, k)
        raise FacefitError(f"feature points {which[0]} and {which[1]} are at the same spot: "
                           "move one of them (the warp would be singular)")
    rbf = rbf_from_config(rbf_cfg, affine).fit(source, target - source)
    return vertices + rbf(vertices), rbf
