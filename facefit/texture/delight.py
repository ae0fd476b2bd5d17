"""Shading removal for the texture: the scan's lighting estimated and divided out of its colours.

A seen colour is taken as albedo times shading, c = rho * s(n), the shading a smooth function of
the surface normal n alone: low-order real spherical harmonics (order 1: 4 functions, order 2: 9),
which hold the irradiance of any distant lighting to a few per cent (Ramamoorthi and Hanrahan
2001) and, on a roughly cylindrical head, a head-mounted lamp's falloff too (it is a function of
the normal's height). Skin's albedo varies slowly, so over the skin texels the shading is what the
normals explain: it is fitted by iteratively reweighted least squares (Tukey's biweight on relative
residuals, so brows, stubble, freckles, specular spots and a missed hair fall out), on the mean of
the three channels ("luminance": one shading, the colour of the light kept with the albedo) or
each channel apart ("rgb"). Dividing it out leaves the albedo, scaled so that the skin's tone stays
(the shading's mean over the fitted skin is 1: "mean"; or the brightness of skin facing the light,
its 95th percentile: "lit"). Cast shadows (under the nose, the chin) and interreflections are not
functions of the normal: they stay, weakened where the fit's dark-below term catches them.

Arrays in, arrays out: colours (k, 3) in [0, 1], normals (k, 3) unit.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# real spherical harmonics' constants (Y_00, Y_1m, Y_2m): the basis is orthonormal on the sphere
_C0, _C1, _C2, _C20, _C22 = 0.282095, 0.488603, 1.092548, 0.315392, 0.546274


def sh_basis(normals: np.ndarray, order: int) -> np.ndarray:
    """(k, (order + 1)^2) real spherical harmonics up to order (0, 1 or 2) at unit normals (k, 3)."""
    n = np.asarray(normals, np.float64)
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    cols = [np.full(len(n), _C0)]
    if order >= 1:
        cols += [_C1 * y, _C1 * z, _C1 * x]
    if order >= 2:
        cols += [_C2 * x * y, _C2 * y * z, _C20 * (3.0 * z * z - 1.0), _C2 * x * z, _C22 * (x * x - y * y)]
    return np.stack(cols, 1)


@dataclass(frozen=True)
class Shading:
    """A fitted shading: coefficients (b, c) of sh_basis(order) per channel (c = 1: one shading for
    all three), scale (c,) dividing them so that the kept tone's shading is 1; floor the least
    shading divided by (deep shadow is not brightened past 1/floor); report: what was found."""

    order: int
    coefficients: np.ndarray
    scale: np.ndarray
    floor: float
    report: dict = field(default_factory=dict)

    def at(self, normals: np.ndarray) -> np.ndarray:
        """(k, 3) the relative shading at unit normals (k, 3), floored."""
        s = sh_basis(normals, self.order) @ self.coefficients / self.scale
        s = np.maximum(s, self.floor)
        return np.broadcast_to(s, (len(s), 3)) if s.shape[1] == 1 else s

    def remove(self, colours: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """(k, 3) colours (k, 3) with the shading at normals (k, 3) divided out, clipped to [0, 1]."""
        return np.clip(np.asarray(colours, np.float64) / self.at(normals), 0.0, 1.0)


def _tukey(r: np.ndarray) -> np.ndarray:
    """Tukey's biweight of residuals r (k,) against their robust scale (1.4826 MAD, c = 4.685)."""
    s = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    u = r / max(4.685 * s, 1e-9)
    return np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)


def _solve(B: np.ndarray, t: np.ndarray, w: np.ndarray, ridge: float) -> np.ndarray:
    """Weighted least squares B a = t (t (k, c)), the non-constant coefficients pulled to 0 by ridge."""
    BW = B * w[:, None]
    A = BW.T @ B
    reg = np.full(B.shape[1], ridge * float(w.sum()))
    reg[0] = 0.0
    return np.linalg.solve(A + np.diag(reg), BW.T @ t)


def fit_shading(colours: np.ndarray, normals: np.ndarray, order: int = 2, channels: str = "luminance",
                tone: str = "mean", iterations: int = 6, ridge: float = 1e-3, floor: float = 0.3,
                max_samples: int = 40000) -> Shading:
    """The shading of skin colours (k, 3) in [0, 1] at unit normals (k, 3) (see the module's text).
    channels "luminance" (one shading) or "rgb" (one a channel); tone "mean" or "lit" (what keeps
    its brightness); iterations of reweighting; ridge: the pull of the non-constant coefficients
    to 0 (a fit from few or clustered normals stays near flat); floor: the least relative shading
    divided by; at most max_samples colours (an even stride) are used."""
    C = np.asarray(colours, np.float64)
    N = np.asarray(normals, np.float64)
    if len(C) > max_samples:
        pick = np.linspace(0, len(C) - 1, max_samples).astype(np.int64)
        C, N = C[pick], N[pick]
    B = sh_basis(N, order)
    lum = C.mean(1)
    w = (lum > 0.02).astype(np.float64)  # black (unscanned) pixels carry no shading
    a = _solve(B, lum[:, None], w, ridge)
    for _ in range(iterations):
        f = np.maximum(B @ a[:, 0], 1e-3)
        r = lum / f - 1.0  # relative: an albedo's deviation scales with the shading
        w = _tukey(r) * (lum > 0.02) / f ** 2  # relative residuals' least squares
        a = _solve(B, lum[:, None], w, ridge)
    inlier = w > 0
    r = lum / np.maximum(B @ a[:, 0], 1e-3) - 1.0
    if channels == "rgb":
        a = _solve(B, C, w, ridge)
    f = B @ a  # (k, c)
    if tone == "lit":
        scale = np.percentile(f[inlier], 95, axis=0) if inlier.any() else f.max(0)
    else:
        scale = f[inlier].mean(0) if inlier.any() else f.mean(0)
    scale = np.maximum(scale, 1e-6)
    s = np.maximum(f / scale, floor).mean(1)
    lo, hi = (np.percentile(s[inlier], (5, 95)) if inlier.any() else (1.0, 1.0))
    # the first-order coefficients are the dominant light's direction (the normals' frame), the constant its ambient part
    lvec = a[1:4].mean(1)[[2, 0, 1]] if order >= 1 else np.zeros(3)  # (x, y, z) from (y, z, x)
    direct = float(np.linalg.norm(lvec)) * _C1 / max(float(a[0].mean()) * _C0, 1e-9)
    log_before = np.log(np.maximum(lum[inlier], 1e-3))
    log_after = log_before - np.log(s[inlier])
    report = {
        "order": order, "channels": channels, "tone": tone, "samples": int(len(C)),
        "inlier_share": round(float(inlier.mean()), 4),
        "shading_p5_p95": [round(float(lo), 4), round(float(hi), 4)],
        "light_direction": (lvec / max(float(np.linalg.norm(lvec)), 1e-12)).round(4).tolist(),
        "directional_over_ambient": round(direct, 4),
        # the skin's log-brightness spread over the inliers before and after: what the shading explained
        "log_brightness_sd_before": round(float(log_before.std()), 4),
        "log_brightness_sd_after": round(float(log_after.std()), 4),
        # the fit's residual: the inliers' relative deviation from it (albedo variation and noise)
        "relative_residual_rms": round(float(np.sqrt(np.mean(r[inlier] ** 2))) if inlier.any() else 0.0, 4),
    }
    return Shading(order, a, scale, float(floor), report)
