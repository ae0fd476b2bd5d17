"""One scattered-data interpolator (radial basis functions), used twice in facefit:

* the 3D warp of the generic head (paper Eq. 1-4): displacements at feature points, multiquadric
  kernel with per-centre locality rho_j, affine part M v + t with the side conditions of Eq. 4;
* the measurement -> eigenmesh-coefficient map (Eq. 8-12): no affine part, R Y = A.

The square system [[Phi + lambda I, P], [P^T, 0]] [c; a] = [f; 0] is solved by an LU factorisation
(scipy.linalg.lu_factor). Phi_ij = phi_j(||x_i - x_j||) is not symmetric because rho_j is per centre.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from .errors import FacefitError

KERNELS = ("multiquadric", "inverse_multiquadric", "gaussian", "thin_plate", "biharmonic")


def kernel_values(kernel: str, r: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """phi_j(r) for distances r (m, n) to n centres with locality rho (n,): (m, n) float."""
    if kernel == "multiquadric":
        return np.sqrt(r * r + rho * rho)
    if kernel == "inverse_multiquadric":
        return 1.0 / np.sqrt(r * r + rho * rho)
    if kernel == "gaussian":
        return np.exp(-((r / rho) ** 2))
    if kernel == "thin_plate":
        with np.errstate(divide="ignore", invalid="ignore"):
            out = r * r * np.log(r)
        return np.where(r > 0, out, 0.0)
    if kernel == "biharmonic":
        return r.copy()
    raise FacefitError(f"unknown RBF kernel '{kernel}': expected one of {', '.join(KERNELS)}")


def pairwise_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances between rows of a (m, d) and b (n, d): (m, n) float."""
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.sqrt(np.maximum(d2, 0.0))


def nearest_other_distance(centres: np.ndarray) -> np.ndarray:
    """(n,) distance from each centre (n, d) to its nearest other centre (Eq. 2's rho_j)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(centres).query(centres, k=2)
    return d[:, 1]


class RBFInterpolator:
    """f(x) = sum_j c_j phi_j(||x - x_j||) [+ M x + t], fitted to values at centres.

    kernel: one of KERNELS. affine: include the affine part and Eq. 4's side conditions.
    smoothing: ridge term lambda on the kernel matrix's diagonal, in units of the kernel matrix's
    mean absolute entry (0 = exact interpolation); use for many noisy correspondences.
    rho: per-centre locality (n,) or a scalar; default (None) the distance to the nearest other centre.
    """

    def __init__(self, kernel: str = "multiquadric", affine: bool = True, smoothing: float = 0.0,
                 rho: float | np.ndarray | None = None, duplicate_tol: float = 1e-9, rcond_min: float = 1e-14):
        if kernel not in KERNELS:
            raise FacefitError(f"unknown RBF kernel '{kernel}': expected one of {', '.join(KERNELS)}")
        if not (np.isfinite(smoothing) and smoothing >= 0):
            raise FacefitError(f"RBF smoothing {smoothing} is invalid: give a number >= 0")
        self.kernel = kernel
        self.affine = bool(affine)
        self.smoothing = float(smoothing)
        self.rho_given = rho
        self.duplicate_tol = float(duplicate_tol)
        self.rcond_min = float(rcond_min)
        self.centres = self.rho = self.coef = self.poly = None
        self.shift = self.scale = None

    # -- fitting -------------------------------------------------------------------------
    def fit(self, centres: np.ndarray, values: np.ndarray) -> "RBFInterpolator":
        """centres (n, d) float, values (n,) or (n, k) float. Returns self."""
        from scipy.linalg import LinAlgWarning, lapack, lu_factor, lu_solve
        import warnings

        x = np.asarray(centres, np.float64)
        if x.ndim != 2:
            raise FacefitError(f"RBF centres must be an (n, d) array, got shape {x.shape}: reshape them")
        f = np.asarray(values, np.float64)
        self._values_1d = f.ndim == 1
        f = f.reshape(len(f), -1) if f.ndim == 1 else f
        n, d = x.shape
        if len(f) != n:
            raise FacefitError(f"RBF got {n} centres but {len(f)} values: give one value row per centre")
        if not (np.isfinite(x).all() and np.isfinite(f).all()):
            bad = np.nonzero(~(np.isfinite(x).all(1) & np.isfinite(f).all(1)))[0][:5].tolist()
            raise FacefitError(f"RBF centres/values {bad} contain NaN or infinity: drop or fix those points")
        need = d + 1 if self.affine else 1
        if n < need:
            raise FacefitError(f"RBF needs at least {need} centres in {d}D (got {n}): give more points")
        span = float(np.ptp(x, axis=0).max()) or 1.0
        if n > 1:
            nn = nearest_other_distance(x)
            if nn.min() <= self.duplicate_tol * span:
                i = int(nn.argmin())
                j = int(np.argsort(np.linalg.norm(x - x[i], axis=1))[1])
                raise FacefitError(f"RBF centres {i} and {j} are at the same spot: remove the duplicate point")
        else:
            nn = np.array([span])
        # the polynomial part uses normalised coordinates (same span of polynomials, better conditioning)
        self.shift = x.mean(0)
        self.scale = float(np.sqrt(((x - self.shift) ** 2).sum(1).mean())) or 1.0
        if self.affine:
            P = np.hstack([np.ones((n, 1)), (x - self.shift) / self.scale])
            sv = np.linalg.svd(P, compute_uv=False)
            if sv[-1] < 1e-9 * sv[0]:
                raise FacefitError(
                    f"RBF centres are affinely degenerate (all on one {'plane' if d == 3 else 'hyperplane'}): "
                    "give centres that span all dimensions, or use affine=False")
        if self.rho_given is None:
            rho = nn
        else:
            rho = np.broadcast_to(np.asarray(self.rho_given, np.float64), (n,)).copy()
            if not (np.isfinite(rho).all() and (rho > 0).all()):
                raise FacefitError("RBF rho must be finite and > 0: give a positive locality")
        Phi = kernel_values(self.kernel, pairwise_distances(x, x), rho[None, :])
        if self.smoothing > 0:
            # multiquadric and r are conditionally NEGATIVE definite: their ridge goes the other way
            sign = -1.0 if self.kernel in ("multiquadric", "biharmonic") else 1.0
            Phi = Phi + sign * self.smoothing * (float(np.abs(Phi).mean()) or 1.0) * np.eye(n)
        m = P.shape[1] if self.affine else 0
        A = np.zeros((n + m, n + m))
        A[:n, :n] = Phi
        if self.affine:
            A[:n, n:] = P
            A[n:, :n] = P.T
        rhs = np.zeros((n + m, f.shape[1]))
        rhs[:n] = f
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LinAlgWarning)
            lu, piv = lu_factor(A, check_finite=False)
            anorm = np.abs(A).sum(0).max()
            rcond, _ = lapack.dgecon(lu, anorm, norm="1")
        if not np.isfinite(rcond) or rcond < self.rcond_min:
            raise FacefitError(
                f"RBF system is singular (reciprocal condition {rcond:.1e}): remove coincident or redundant "
                "points, or add smoothing")
        sol = lu_solve((lu, piv), rhs, check_finite=False)
        if not np.isfinite(sol).all():
            raise FacefitError("RBF solve gave NaN: the points are degenerate; remove duplicates or add smoothing")
        self.centres, self.rho = x, rho
        self.coef, self.poly = sol[:n], sol[n:]
        return self

    # -- evaluation ----------------------------------------------------------------------
    def __call__(self, points: np.ndarray, chunk: int = 8192) -> np.ndarray:
        """Values at points (m, d): (m, k) float, or (m,) when fitted to 1-D values."""
        if self.coef is None:
            raise FacefitError("RBF interpolator is not fitted: call fit(centres, values) first")
        q = np.asarray(points, np.float64)
        if q.ndim != 2 or q.shape[1] != self.centres.shape[1]:
            raise FacefitError(f"RBF points must be (m, {self.centres.shape[1]}), got {q.shape}: reshape them")
        if not np.isfinite(q).all():
            raise FacefitError("RBF query points contain NaN or infinity: clean them first")
        out = np.empty((len(q), self.coef.shape[1]))
        for s in range(0, len(q), chunk):  # chunks keep the (chunk, n) kernel block small
            qs = q[s:s + chunk]
            out[s:s + chunk] = kernel_values(self.kernel, pairwise_distances(qs, self.centres),
                                             self.rho[None, :]) @ self.coef
            if self.affine:
                out[s:s + chunk] += self.poly[0] + ((qs - self.shift) / self.scale) @ self.poly[1:]
        return out[:, 0] if self._values_1d else out

    evaluate = __call__

    # -- persistence ---------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write the fitted interpolator to an .npz file (atomically)."""
        if self.coef is None:
            raise FacefitError("RBF interpolator is not fitted: nothing to save")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".npz", dir=path.parent)
        os.close(fd)
        try:
            np.savez(tmp, kernel=np.array(self.kernel), affine=np.array(self.affine),
                     smoothing=np.array(self.smoothing), centres=self.centres, rho=self.rho, coef=self.coef,
                     poly=self.poly, shift=self.shift, scale=np.array(self.scale),
                     values_1d=np.array(self._values_1d))
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "RBFInterpolator":
        path = Path(path)
        if not path.is_file():
            raise FacefitError(f"RBF file {path} not found: give a file written by RBFInterpolator.save")
        z = np.load(path, allow_pickle=False)
        out = cls(str(z["kernel"]), bool(z["affine"]), float(z["smoothing"]))
        out.centres, out.rho, out.coef, out.poly = z["centres"], z["rho"], z["coef"], z["poly"]
        out.shift, out.scale, out._values_1d = z["shift"], float(z["scale"]), bool(z["values_1d"])
        return out


def rbf_from_config(cfg=None, affine: bool | None = None) -> RBFInterpolator:
    """An RBFInterpolator of the [rbf] section (a register.config.RBFConfig; None: the configuration's);
    affine, when given, replaces the section's."""
    if cfg is None:
        from .config import load_config, section
        from .register.config import RBFConfig

        cfg = section(load_config(), "rbf", RBFConfig)
    return RBFInterpolator(kernel=cfg.kernel, affine=cfg.affine if affine is None else affine, smoothing=cfg.smoothing)
