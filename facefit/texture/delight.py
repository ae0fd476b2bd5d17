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


def shading_basis(normals: np.ndarray, order: int, view_cos: np.ndarray | None = None) -> np.ndarray:
    """(k, b) the shading's basis at unit normals (k, 3): sh_basis(order), and where a lamp moves with
    the scanner, the cosine between normal and scanner ray view_cos (k,) clamped at 0 and its square
    (a lamp's falloff with incidence, Lambertian or not)."""
    B = sh_basis(normals, order)
    if view_cos is None:
        return B
    t = np.clip(np.asarray(view_cos, np.float64), 0.0, 1.0)
    return np.concatenate([B, t[:, None], (t * t)[:, None]], 1)


def cylindrical_scanner_axis(vertices: np.ndarray, uv: np.ndarray | None,
                             min_alignment: float = 0.95, max_points: int = 20000) -> tuple[np.ndarray, np.ndarray] | None:
    """The axis (point (3,), unit direction (3,)) of the cylindrical range scanner that made a scan
    (vertices (n, 3), uv (n, 2)), or None when the uv are not a cylindrical range image: a regular
    pixel grid (texture.head.uv_grid_size) whose u runs once round the points (each column's points lie
    in the half-plane of its angle 2 pi u about an axis, to min_alignment: the mean cosine between
    each point's direction from the axis and its column's). v is the height along the axis. At most
    max_points vertices (an even stride) are looked at."""
    from .head import uv_grid_size

    if uv is None or len(vertices) < 100:
        return None
    uv = np.asarray(uv, np.float64)
    ok = np.isfinite(uv).all(1)
    P, uv = np.asarray(vertices, np.float64)[ok], uv[ok]
    if len(P) > max_points:  # an even stride: the grid and the axis show in a sample
        pick = np.linspace(0, len(P) - 1, max_points).astype(np.int64)
        P, uv = P[pick], uv[pick]
    if len(P) < 100 or uv_grid_size(uv) is None or np.ptp(uv[:, 0]) < 0.9:
        return None
    # the axis direction: the positions' regression on the row coordinate v
    vc = uv[:, 1] - uv[:, 1].mean()
    a = (P - P.mean(0)).T @ vc
    if np.linalg.norm(a) < 1e-9:
        return None
    a /= np.linalg.norm(a)
    e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    q = np.stack([P @ e1, P @ e2], 1)
    theta = 2.0 * np.pi * uv[:, 0]
    c = q.mean(0)
    for _ in range(3):
        alpha = np.arctan2(q[:, 1] - c[1], q[:, 0] - c[0])
        best = None
        for sign in (1.0, -1.0):
            z = np.exp(1j * (alpha - sign * theta)).mean()
            if best is None or abs(z) > abs(best[1]):
                best = (sign, z)
        sign, z = best
        ang = sign * theta + np.angle(z)
        d = np.stack([np.cos(ang), np.sin(ang)], 1)
        # the axis meets every column's plane: cross(d, q - c) = 0, linear in c
        A = np.stack([-d[:, 1], d[:, 0]], 1)  # cross(d, c) = d0 c1 - d1 c0
        rhs = d[:, 0] * q[:, 1] - d[:, 1] * q[:, 0]
        c = np.linalg.lstsq(A, rhs, rcond=None)[0]
    r = q - c
    align = float(((r * d).sum(1) / np.maximum(np.linalg.norm(r, axis=1), 1e-9)).mean())
    if align < min_alignment:
        return None
    return c[0] * e1 + c[1] * e2, a


def radial_view_cos(points: np.ndarray, normals: np.ndarray, axis: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(k,) cosine between unit normals (k, 3) at points (k, 3) and the ray of a cylindrical scanner
    (axis: point, direction) back to them: the direction from the axis, perpendicular to it."""
    c, a = axis
    r = np.asarray(points, np.float64) - c
    r -= (r @ a)[:, None] * a
    r /= np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-9)
    return (np.asarray(normals, np.float64) * r).sum(1)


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

    def at(self, normals: np.ndarray, view_cos: np.ndarray | None = None) -> np.ndarray:
        """(k, 3) the relative shading at unit normals (k, 3) (and scanner-ray cosines (k,) when it
        was fitted with them), floored."""
        s = shading_basis(normals, self.order, view_cos) @ self.coefficients / self.scale
        s = np.maximum(s, self.floor)
        return np.broadcast_to(s, (len(s), 3)) if s.shape[1] == 1 else s

    def remove(self, colours: np.ndarray, normals: np.ndarray, view_cos: np.ndarray | None = None) -> np.ndarray:
        """(k, 3) colours (k, 3) with the shading at normals (k, 3) divided out, clipped to [0, 1]."""
        return np.clip(np.asarray(colours, np.float64) / self.at(normals, view_cos), 0.0, 1.0)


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
                max_samples: int = 40000, view_cos: np.ndarray | None = None) -> Shading:
    """The shading of skin colours (k, 3) in [0, 1] at unit normals (k, 3) (see the module's text).
    channels "luminance" (one shading) or "rgb" (one a channel); tone "mean" or "lit" (what keeps
    its brightness); iterations of reweighting; ridge: the pull of the non-constant coefficients
    to 0 (a fit from few or clustered normals stays near flat); floor: the least relative shading
    divided by; at most max_samples colours (an even stride) are used. view_cos (k,): the cosine
    between each normal and the scanner's ray, when a lamp moves with the scanner (shading_basis)."""
    C = np.asarray(colours, np.float64)
    N = np.asarray(normals, np.float64)
    if len(C) > max_samples:
        pick = np.linspace(0, len(C) - 1, max_samples).astype(np.int64)
        C, N = C[pick], N[pick]
        view_cos = None if view_cos is None else np.asarray(view_cos)[pick]
    B = shading_basis(N, order, view_cos)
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
        "scanner_lamp": view_cos is not None,
        # the lamp's part: the shading it adds to skin facing it squarely, against the kept tone's
        **({"scanner_lamp_gain": round(float((a[-2] + a[-1]).mean() / scale.mean()), 4)} if view_cos is not None else {}),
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
