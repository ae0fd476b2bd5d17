"""`ShapeModel`: region PCA + anthropometric RBF control + blending (paper section 5).

build:     fits rigidly normalised onto the generic head (FitResult.head_frame_vertices, Eq. 5-6's
           rotation + translation only) -> per region the mean psi_0 and the eigenmeshes keeping tau of
           the variance; every fit measured (anthropometry.Measurer), normalised by the maximum (Eq. 7);
           the example coefficients (least squares in the truncated orthonormal basis, i.e. the
           projection); per region an RBF (facefit.rbf, multiquadric, rho_i to the nearest other
           example, no affine part, LU: Eq. 8-12) from the region's measurements to its coefficients.
synthesise: requested measurements -> for each feature with a request, coefficients from its RBF
           (from the average head: absolute, the paper's; from a person: the RBF's change between the
           person's measurements and the requested ones, added to the person's own coefficients);
           optional refinement (Gauss-Newton on the coefficients, the other features' too, so that
           the measured head hits the requests and keeps every other measurement, inside a
           Mahalanobis bound); region shapes from the eigenmeshes, blended into the head with Eq. 13
           (blend.py). Optionally the unset measurements follow the set ones by the database's
           covariance (correlated_change).

Saved as one folder (FORMAT, FORMAT_VERSION; docs/shape_model.md gives its contents): model.json,
arrays.npz, rbf_<region>.npz.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FacefitError
from .anthropometry import Measurement, Measurer, parse_catalog
from .blend import RegionBlend, blend_displacement, region_blend

# [model] keys read when a model is used, not when it is built: the current configuration's win over
# the ones saved in model.json (so `--config` tunes synthesis without a rebuild)
RUNTIME_KEYS = ("range_margin", "refine", "refine_other_regions", "refine_other_prior_factor", "refine_iterations",
                "refine_request_weight",
                "refine_keep_weight", "refine_prior_weight", "refine_mahalanobis_quantile", "refine_tolerance",
                "export_sd", "export_components")
FORMAT = "facefit-shape-model"
FORMAT_VERSION = 1
MODEL_FILES = ("model.json", "arrays.npz")


def generic_fingerprint(head=None) -> str:
    """The fingerprint of the generic head a model is built on (GenericHead.fingerprint); a model from
    another head is refused on load."""
    from ..generic import load_generic_head

    return (head or load_generic_head()).fingerprint()


def region_vertices(head, name: str) -> np.ndarray:
    """(n_F,) head vertex indices of a feature region: the generic head's regions ('eyes', 'nose',
    'mouth', 'chin', facefit/data/regions.json) and 'ears' (both ears' vertex sets, beyond the paper)."""
    if name == "ears":
        return np.concatenate([head.ear_vertices("l"), head.ear_vertices("r")])
    return head.region(name)


@dataclass
class RegionModel:
    """One feature region. vertices (n_F,) int head indices; mean (n_F, 3) psi_0; basis (k, 3 n_F)
    orthonormal eigenmeshes; eigenvalues (k,) mm^2; total_variance (sum of all eigenvalues);
    coefficients (M, k) of the examples; rows (m_F,) int: its measurements in the catalogue;
    rbf: the fitted RBFInterpolator (normalised measurements (m_F,) -> coefficients (k,));
    blend: Eq. 13's offline part."""

    name: str
    vertices: np.ndarray
    mean: np.ndarray
    basis: np.ndarray
    eigenvalues: np.ndarray
    total_variance: float
    n_components_all: int
    coefficients: np.ndarray
    rows: np.ndarray
    rbf: object
    blend: RegionBlend

    @property
    def k(self) -> int:
        return len(self.eigenvalues)

    @property
    def variance_kept(self) -> float:
        return float(self.eigenvalues.sum() / self.total_variance) if self.total_variance > 0 else 1.0

    def shape(self, coefficients: np.ndarray) -> np.ndarray:
        """(n_F, 3) region vertices of coefficients (k,) (Eq. 5 truncated)."""
        return self.mean + (coefficients @ self.basis).reshape(-1, 3)

    def project(self, region_vertices: np.ndarray) -> np.ndarray:
        """(k,) coefficients of region vertices (n_F, 3) (Eq. 6)."""
        return (region_vertices - self.mean).reshape(-1) @ self.basis.T


@dataclass(frozen=True)
class Synthesis:
    """A synthesised head. vertices (n, 3) mm in the model frame (the generic head's);
    start (n, 3) the head it started from; requested / achieved / start_values {name: value} in units;
    edited: the features with a request; moved: the features whose coefficients changed (with
    refine_other_regions, the others too, keeping their measurements); coefficients {region: (k,)}; gave_way {region: bool} (the Mahalanobis bound shrank the
    refinement's coefficients); refine_iterations; seconds."""

    vertices: np.ndarray
    start: np.ndarray
    requested: dict
    achieved: dict
    start_values: dict
    edited: tuple
    moved: tuple
    coefficients: dict
    gave_way: dict
    refine_iterations: int
    seconds: float


class ShapeModel:
    """The shape model. Build with ShapeModel.build(heads, ids, cfg), or load with ShapeModel.load(path)."""

    def __init__(self, catalog: tuple[Measurement, ...], regions: dict[str, RegionModel], measurements: np.ndarray,
                 mean_head: np.ndarray, example_ids: list[str], config: dict, excluded: list | None = None,
                 fingerprint: str | None = None, info: dict | None = None):
        self.catalog = tuple(catalog)
        self.names = [m.name for m in self.catalog]
        self.regions = regions
        self.measurements = np.asarray(measurements, np.float64)  # (M, m) in units
        self.measurement_max = self.measurements.max(0)
        self.measurement_min = self.measurements.min(0)
        self.mean_head = np.asarray(mean_head, np.float64)
        self.example_ids = list(example_ids)
        self.config = dict(config)
        self.excluded = list(excluded or [])
        self.fingerprint = fingerprint or generic_fingerprint()
        self.info = dict(info or {})
        self._measurer = None
        self._curves = None  # the tangential curves a saved model carries (found once, at build)
        self._gain = None
        self._covariance = None

    # -- derived, lazily ---------------------------------------------------------------------------
    @property
    def measurer(self) -> Measurer:
        if self._measurer is None:
            self._measurer = Measurer(self.catalog, tangential_method=self.config["tangential_method"],
                                      curves=self._curves, curve_methods=self.info.get("curve_methods_list"))
        return self._measurer

    @property
    def measurement_covariance(self) -> np.ndarray:
        """(m, m) the database's measurement covariance, computed once (correlated_change runs per edit)."""
        if self._covariance is None:
            self._covariance = np.cov(self.measurements, rowvar=False)
        return self._covariance

    @property
    def measurement_range(self) -> np.ndarray:
        return np.maximum(self.measurement_max - self.measurement_min, 1e-9)

    def _gains(self) -> dict[str, np.ndarray]:
        """{region: (k, r, 3)}: each eigenmesh's blended displacement at the measured vertices (the
        head is linear in the coefficients, so this is the refinement's whole geometry)."""
        if self._gain is None:
            vid = self.measurer.vertex_ids
            self._gain = {}
            for name, reg in self.regions.items():
                B = reg.basis.reshape(reg.k, -1, 3)[:, reg.blend.nearest[vid]]
                self._gain[name] = B * reg.blend.weight[vid][None, :, None]
        return self._gain

    @property
    def n_examples(self) -> int:
        return len(self.example_ids)

    def index(self, name: str) -> int:
        if name not in self.names:
            import difflib

            close = difflib.get_close_matches(name, self.names, n=4, cutoff=0.5)
            hint = f"did you mean {', '.join(close)}?" if close else "see `facefit model-info MODEL`"
            raise FacefitError(f"unknown measurement '{name}': {hint}")
        return self.names.index(name)

    # -- build -------------------------------------------------------------------------------------
    @classmethod
    def build(cls, heads: np.ndarray, example_ids: list[str], cfg, catalog=None, head=None,
              excluded: list | None = None) -> "ShapeModel":
        """heads (M, n, 3) mm, rigidly normalised onto the generic head; cfg a ModelConfig."""
        from ..generic import load_generic_head
        from ..mesh import bbox_diagonal
        from ..rbf import RBFInterpolator
        from .anthropometry import load_catalog

        t0 = time.perf_counter()
        head = head or load_generic_head()
        catalog = tuple(catalog or load_catalog())
        H = np.asarray(heads, np.float64)
        M = len(H)
        if H.ndim != 3 or H.shape[1:] != head.vertices.shape:
            raise FacefitError(f"heads must be (M, {head.n_vertices}, 3) in the generic topology, got {H.shape}")
        if M < cfg.min_fits:
            raise FacefitError(f"{M} usable fits are too few for a shape model: give at least {cfg.min_fits} "
                               "([model] min_fits)")
        if not np.isfinite(H).all():
            raise FacefitError("a fit has NaN or infinite vertices: fix or remove it")
        # the tangential curves on the database's mean head (the population's surface, not the template's)
        measurer = Measurer(catalog, head, cfg.tangential_method, reference=H.mean(0))
        Q = measurer.measure_batch(H)
        qmax = Q.max(0)
        bad = [catalog[j].name for j in np.nonzero(~(qmax > 0) | ~np.isfinite(qmax))[0]]
        if bad:
            raise FacefitError(f"measurements {bad[:4]} are not positive on the database: Eq. 7 needs positive "
                               "values; fix the catalogue's landmark order")
        beta = cfg.beta_fraction * bbox_diagonal(head.vertices)
        regions = {}
        for name in cfg.regions:
            idx = region_vertices(head, name)
            rows = np.array([j for j, m in enumerate(catalog) if m.feature == name], np.int64)
            if len(rows) == 0:
                raise FacefitError(f"region '{name}' has no measurements in the catalogue: add some or drop the region")
            X = H[:, idx].reshape(M, -1)
            mu = X.mean(0)
            _, S, Vt = np.linalg.svd(X - mu, full_matrices=False)
            lam = S ** 2 / max(M - 1, 1)
            total = float(lam.sum())
            keep = int(np.searchsorted(np.cumsum(lam), cfg.tau * total - 1e-12 * total) + 1)
            keep = max(1, min(keep, int((lam > 1e-12 * max(total, 1e-300)).sum()) or 1))
            basis = Vt[:keep]
            A = (X - mu) @ basis.T  # least squares in the orthonormal truncated basis
            q = Q[:, rows] / qmax[rows]
            try:
                rbf = RBFInterpolator(cfg.rbf_kernel, affine=False, smoothing=cfg.rbf_smoothing).fit(q, A)
            except FacefitError as exc:
                raise FacefitError(f"region {name}: {exc}") from None
            regions[name] = RegionModel(name, idx, mu.reshape(-1, 3), basis, lam[:keep], total, len(lam), A, rows,
                                        rbf, region_blend(head.vertices, idx, beta, cfg.blend_cutoff))
        info = {"build_seconds": round(time.perf_counter() - t0, 3), "beta_mm": round(float(beta), 3),
                "curve_methods": dict(zip([m.name for m in catalog if m.type == "tangential"], measurer.curve_methods)),
                "curve_methods_list": list(measurer.curve_methods)}
        model = cls(catalog, regions, Q, H.mean(0), example_ids, cfg.to_dict(), excluded, generic_fingerprint(head), info)
        model._measurer = measurer
        return model

    # -- evaluation --------------------------------------------------------------------------------
    def normalised(self, values: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Eq. 7: values in units divided by the database maximum (rows: which measurements)."""
        mx = self.measurement_max if rows is None else self.measurement_max[rows]
        return np.asarray(values, np.float64) / mx

    def coefficients_at(self, region: str, values: np.ndarray) -> np.ndarray:
        """(k,) RBF coefficients (Eq. 8) at the region's measurements `values` (m_F,) in units."""
        reg = self.regions[region]
        q = self.normalised(values, reg.rows)[None]
        return reg.rbf(q)[0]

    def region_shape(self, region: str, values: np.ndarray) -> np.ndarray:
        """(n_F, 3) region shape the RBF gives at the region's measurements `values` (m_F,) in units."""
        return self.regions[region].shape(self.coefficients_at(region, values))

    def measure(self, vertices: np.ndarray) -> np.ndarray:
        """(m,) measurements of a head (n, 3) mm."""
        return self.measurer.measure(vertices)

    def from_normalised(self, name: str, value: float) -> float:
        """A value in [0, 1] of the database range -> the measurement's unit."""
        j = self.index(name)
        return float(self.measurement_min[j] + value * (self.measurement_max[j] - self.measurement_min[j]))

    def check_request(self, values: dict[str, float]) -> dict[str, float]:
        """Requested {name: value in units} checked: known names, finite, within the database range
        widened by range_margin of it on each side (else FacefitError)."""
        margin = float(self.config["range_margin"])
        out = {}
        for name, v in values.items():
            j = self.index(name)
            feature = self.catalog[j].feature
            if feature not in self.regions:
                raise FacefitError(f"{name} belongs to the feature '{feature}', which this model has no region for: "
                                   f"build it with [model] regions including \"{feature}\"")
            if not np.isfinite(v):
                raise FacefitError(f"{name} = {v}: give a finite number")
            lo, hi = self.measurement_min[j], self.measurement_max[j]
            pad = margin * (hi - lo)
            if not (lo - pad <= v <= hi + pad):
                unit = self.catalog[j].unit
                raise FacefitError(f"{name} = {v:g} {unit} is outside the database range [{lo:.2f}, {hi:.2f}] {unit} "
                                   f"by more than {100 * margin:g}% of it: give a value in "
                                   f"[{lo - pad:.2f}, {hi + pad:.2f}] ([model] range_margin)")
            out[name] = float(v)
        return out

    def correlated_change(self, q0: np.ndarray, values: dict[str, float]) -> np.ndarray:
        """(m,) targets: the requested values, and for every other measurement the start's value (q0 (m,))
        moved by its expected change given the requested changes, from the database's covariance (the
        Gaussian conditional mean: Sigma_US Sigma_SS^-1 (q_S - q0_S); the paper's future work)."""
        target = np.asarray(q0, np.float64).copy()
        if not values:
            return target
        S = np.array([self.index(n) for n in values], np.int64)
        C = self.measurement_covariance
        Css = C[np.ix_(S, S)] + 1e-9 * np.trace(C) / len(C) * np.eye(len(S))
        delta = np.array([values[self.names[j]] for j in S]) - target[S]
        target += C[:, S] @ np.linalg.solve(Css, delta)
        target[S] = [values[self.names[j]] for j in S]
        return target

    def synthesize(self, values: dict[str, float] | None = None, start: np.ndarray | None = None,
                   refine: bool | None = None, correlated: bool = False) -> Synthesis:
        """A head with the requested measurements {name: value in units}; the others keep the start
        head's (n, 3) mm, model frame (default: the average head), or with correlated=True follow the
        requested ones as the database's covariance predicts (correlated_change). Only the features with a
        request change (and, with refine_other_regions, the others to keep their measurements)."""
        t0 = time.perf_counter()
        values = self.check_request(values or {})
        refine = bool(self.config["refine"]) if refine is None else bool(refine)
        personal = start is not None
        V0 = self.mean_head if start is None else np.asarray(start, np.float64)
        if V0.shape != self.mean_head.shape:
            raise FacefitError(f"the start head has {V0.shape} vertices, the model {self.mean_head.shape}: give a head "
                               "in the generic topology")
        vid = self.measurer.vertex_ids
        S0 = V0[vid]
        q0 = self.measurer.measure_subset(S0[None])[0]
        target = self.correlated_change(q0, values) if correlated else q0.copy()
        for name, v in values.items():
            target[self.index(name)] = v
        asked = tuple(r for r, reg in self.regions.items() if any(self.names[j] in values for j in reg.rows))
        edited = asked
        if refine and asked and self.config["refine_other_regions"]:
            # the other features may move too, to keep their measurements where the blend disturbs them
            edited = tuple(self.regions)
        a0, a_init = {}, {}
        for r in edited:
            reg = self.regions[r]
            a0[r] = reg.project(V0[reg.vertices])
            if r not in asked:
                a_init[r] = a0[r]  # a feature without a request starts where it is
                continue
            rbf_new = self.coefficients_at(r, target[reg.rows])
            a_init[r] = a0[r] + rbf_new - self.coefficients_at(r, q0[reg.rows]) if personal else rbf_new
        a = {r: a_init[r].copy() for r in edited}
        iterations, gave_way = 0, {r: False for r in edited}
        if refine and edited:
            a, iterations, gave_way = self._refine(S0, q0, target, list(values), edited, a0, a_init, asked)
        disp = {r: (a[r] - a0[r]) @ self.regions[r].basis for r in edited}
        disp = {r: d.reshape(-1, 3) for r, d in disp.items()}
        V = V0 + blend_displacement(len(V0), self.edit_blends(edited, asked), disp)
        achieved = self.measurer.measure(V)
        return Synthesis(V, V0, {n: float(v) for n, v in zip(self.names, target)}, self.measurer.as_dict(achieved),
                         self.measurer.as_dict(q0), asked, edited, a, gave_way, iterations, time.perf_counter() - t0)

    def edit_blends(self, edited, asked) -> dict[str, RegionBlend]:
        """{region: RegionBlend} of an edit: the asked features' own blends; a feature that moves only to keep
        its measurements (refine_other_regions) moves only inside the asked features' blend zones (its
        weights times the largest of theirs), so the head outside the edited features and their blend zones
        stays the start's, bit for bit (the contract of --start; before, those vertices moved up to 1.2 mm)."""
        blends = {r: self.regions[r].blend for r in edited}
        if asked and any(r not in asked for r in edited):
            W = self._asked_zone_weight(asked)
            for r in edited:
                if r not in asked:
                    b = self.regions[r].blend
                    blends[r] = RegionBlend(b.nearest, b.weight * W)
        return blends

    def _asked_zone_weight(self, asked) -> np.ndarray:
        """(n,) float: the largest of the asked features' blend weights, where a feature moved only to keep
        its measurements may act (edit_blends, _refine)."""
        return np.max([self.regions[r].blend.weight for r in asked], axis=0)

    def shape_only(self, region: str, values: np.ndarray) -> np.ndarray:
        """The fast path a slider calls: the average head with one region from its RBF at `values`
        (m_F,) in units, blended (Eq. 8 + 5 + 13): (n, 3). No checks, no refinement."""
        reg = self.regions[region]
        d = (self.coefficients_at(region, values) @ reg.basis).reshape(-1, 3)
        return self.mean_head + reg.blend.weight[:, None] * d[reg.blend.nearest]

    def mahalanobis(self, region: str, coefficients: np.ndarray) -> float:
        reg = self.regions[region]
        return float(np.sqrt((coefficients ** 2 / reg.eigenvalues).sum()))

    def mahalanobis_bound(self, region: str) -> float:
        from scipy.special import gammaincinv  # chi-square quantile without scipy.stats' second of import

        k = self.regions[region].k
        return float(np.sqrt(2.0 * gammaincinv(0.5 * k, self.config["refine_mahalanobis_quantile"])))

    def _refine(self, S0, q0, target, requested, edited, a0, a_init, asked=()):
        """Gauss-Newton on the edited regions' coefficients: the measured head hits the requested values
        (constraints of each linearised step, _step) and keeps every other measurement at the start's
        (target (m,)) as well as it can (least squares in shares of the database range, weight
        refine_keep_weight), pulled towards the initial coefficients a_init (the RBF's for the features
        in `asked`, the start's a0 for the others, refine_other_prior_factor times harder) by
        refine_prior_weight (Mahalanobis units). S0 (r, 3): the start's measured vertices. Steps are
        searched back and damped (Levenberg-Marquardt) where the measurements are not linear enough.
        Returns ({region: coefficients}, steps, {region: gave_way}). When a region leaves
        its Mahalanobis bound (the chi-square quantile, or the start's own distance if larger), a pull
        towards the mean shape grows tenfold for that region (the kept measurements give way first);
        after six such rounds the coefficients are moved back onto the bound along the line from the
        start's (the requests give way: gave_way)."""
        cfg = self.config
        G = self._gains()
        if any(r not in asked for r in edited) and asked:
            # the features moved only to keep their measurements act inside the asked ones' blend zones (edit_blends)
            W = self._asked_zone_weight(asked)[self.measurer.vertex_ids]
            G = {r: (G[r] if r in asked else G[r] * W[None, :, None]) for r in edited}
        regs = [self.regions[r] for r in edited]
        sizes = [reg.k for reg in regs]
        slices, s = [], 0
        for k in sizes:
            slices.append(slice(s, s + k))
            s += k
        Gall = np.concatenate([G[r] for r in edited])  # (K, r, 3)
        lam = np.concatenate([reg.eigenvalues for reg in regs])
        x0 = np.concatenate([a0[r] for r in edited])
        xi = np.concatenate([a_init[r] for r in edited])
        bounds = [max(self.mahalanobis_bound(r), self.mahalanobis(r, a0[r])) for r in edited]
        w = np.full(len(target), cfg["refine_keep_weight"]) / self.measurement_range
        req = np.array([self.index(n) for n in requested], np.int64)
        keep = np.ones(len(target), bool)
        keep[req] = False
        w[req] = 1.0 / self.measurement_range[req]
        # the features without a request are pulled harder towards where they start: they move only
        # as far as keeping their measurements is worth
        factor = np.concatenate([np.full(reg.k, 1.0 if asked_r else cfg["refine_other_prior_factor"])
                                 for reg, asked_r in zip(regs, [r in asked for r in edited])])
        prior = cfg["refine_prior_weight"] * factor / lam
        eps = 1e-3 * np.sqrt(lam)
        # the pull towards the mean shape, per region (towards a person's own coefficients measured worse:
        # a start on its bound can only step inwards; edits that gave way: 13 vs 12 of 100 on fits, 14 vs
        # 6 of 20 on the real scan)
        mu = np.zeros(len(edited))

        def merit(x, q, pull):
            # the requests weigh 100 x: the step search follows the constraints first
            r = w * (target - q)
            return (100.0 * (r[req] ** 2).sum() + (r[keep] ** 2).sum() + (prior * (x - xi) ** 2).sum()
                    + (pull * x * x).sum())

        x = xi.copy()
        steps, damp = 0, 0.0
        for _round in range(7):
            pull = np.concatenate([np.full(k, m) for k, m in zip(sizes, mu)]) / lam
            for inner in range(int(cfg["refine_iterations"])):
                S = S0 + np.tensordot(x - x0, Gall, axes=1)
                batch = S[None] + eps[:, None, None] * Gall
                Qb = self.measurer.measure_subset(np.concatenate([S[None], batch]))
                q, J = Qb[0], ((Qb[1:] - Qb[0]) / eps[:, None]).T  # J (m, K)
                r = w * (target - q)
                steps += 1
                # converged: the requests hit, and at least one step taken in this round (a round with a
                # new pull towards the mean must move)
                if np.abs(r[req]).max(initial=0) < cfg["refine_tolerance"] and (inner > 0 or (_round == 0 and steps > 1)):
                    break
                dx = self._step(J, r, w, req, keep, prior + pull + damp / lam, prior * (x - xi) + pull * x,
                                cfg["refine_request_weight"])
                # backtracking: the measurements are not linear far from the start (a full step can overshoot)
                f0 = merit(x, q, pull)
                ts = np.array([1.0, 0.5, 0.25, 0.125, 0.0625])
                trial = S[None] + np.tensordot(ts[:, None] * dx[None], Gall, axes=1)
                fq = [merit(x + t * dx, qt, pull) for t, qt in zip(ts, self.measurer.measure_subset(trial))]
                best = int(np.argmin(fq))
                if fq[best] >= f0:
                    # Levenberg-Marquardt: a rejected step makes the next one shorter and closer to the start
                    damp = max(10.0 * damp, 1e-4)
                    if damp > 1e2:
                        break
                    continue
                damp *= 0.1
                x = x + ts[best] * dx
            dist = np.array([self.mahalanobis(r, x[sl]) for r, sl in zip(edited, slices)])
            over = dist > np.array(bounds) * (1 + 1e-9)
            if not over.any():
                break
            mu = np.where(over, np.maximum(mu * 10.0, 1e-4), mu)
        out, gave_way = {}, {}
        for r, sl, bound in zip(edited, slices, bounds):
            ar, ar0 = x[sl], x0[sl]
            dist = self.mahalanobis(r, ar)
            gave_way[r] = bool(dist > bound * (1 + 1e-9))
            if gave_way[r]:
                # onto the bound along the line from the start's coefficients (inside it by construction)
                lam_r = self.regions[r].eigenvalues
                d = ar - ar0
                qa, qb, qc = (d * d / lam_r).sum(), 2 * (ar0 * d / lam_r).sum(), (ar0 * ar0 / lam_r).sum() - bound ** 2
                t = (-qb + np.sqrt(max(qb * qb - 4 * qa * qc, 0.0))) / (2 * qa) if qa > 0 else 0.0
                ar = ar0 + np.clip(t, 0.0, 1.0) * d
            out[r] = ar
        return out, steps, gave_way

    @staticmethod
    def _step(J, r, w, req, keep, diag, grad, request_weight):
        """One linearised refinement step dx (K,) from the Jacobian J (m, K), weighted residuals r (m,),
        weights w (m,), the requested rows req and kept rows keep (bool (m,)); diag (K,) the quadratic
        terms' weights (priors, damping) and grad (K,) their gradient at the current coefficients.
        The requests are constraints (KKT) when the coefficients can meet them all (their Jacobian has
        full row rank), the kept measurements least squares; otherwise the requests are least squares
        too, request_weight times the kept ones'. (A block Gauss-Seidel variant, the other features'
        coefficients serving only the kept measurements, measured worse: 104 single requests, others
        moved 0.73 -> 1.14% and 2 gave way.)"""
        Jk = w[keep, None] * J[keep]
        Jr = w[req, None] * J[req]
        A = Jk.T @ Jk + np.diag(diag)
        b = Jk.T @ r[keep] - grad
        rank = np.linalg.matrix_rank(Jr, tol=1e-8 * max(np.abs(Jr).max(initial=0.0), 1e-300))
        if rank == len(req):
            K = np.block([[A, Jr.T], [Jr, np.zeros((len(req), len(req)))]])
            return np.linalg.lstsq(K, np.concatenate([b, r[req]]), rcond=1e-12)[0][:J.shape[1]]
        big = request_weight ** 2
        return np.linalg.solve(A + big * Jr.T @ Jr, b + big * Jr.T @ r[req])

    # -- persistence -------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write the model folder atomically: model.json, arrays.npz, rbf_<region>.npz."""
        from .. import __version__
        from ..pipeline.cache import atomic_dir

        path = Path(path)
        with atomic_dir(path) as tmp:
            arrays = {"mean_head": self.mean_head, "measurements": self.measurements}
            for k, (ci, cj, ct) in enumerate(self.measurer.curves):
                arrays[f"curve{k}.i"], arrays[f"curve{k}.j"], arrays[f"curve{k}.t"] = ci, cj, ct
            regions = {}
            for name, reg in self.regions.items():
                for key in ("vertices", "mean", "basis", "eigenvalues", "coefficients", "rows"):
                    arrays[f"{name}.{key}"] = getattr(reg, key)
                arrays[f"{name}.blend_nearest"] = reg.blend.nearest
                arrays[f"{name}.blend_weight"] = reg.blend.weight
                reg.rbf.save(tmp / f"rbf_{name}.npz")
                regions[name] = {"n_vertices": int(len(reg.vertices)), "eigenmeshes": reg.k,
                                 "components_all": reg.n_components_all, "variance_kept": round(reg.variance_kept, 6),
                                 "total_variance": reg.total_variance,
                                 "measurements": [self.names[j] for j in reg.rows]}
            with open(tmp / "arrays.npz", "wb") as fh:
                np.savez(fh, **arrays)
            meta = {"format": FORMAT, "version": FORMAT_VERSION, "facefit_version": __version__,
                    "generic_head": self.fingerprint, "config": self.config, "regions": regions,
                    "region_order": list(self.regions),
                    "catalog": [m.to_dict() for m in self.catalog], "examples": self.example_ids,
                    "excluded": self.excluded, "info": self.info}
            (tmp / "model.json").write_text(json.dumps(meta, indent=1, sort_keys=True, default=_jsonable) + "\n")
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, check_generic: bool = True) -> "ShapeModel":
        """Read a model folder (FacefitError when incomplete, of another format version or generic head)."""
        import zipfile

        from ..rbf import RBFInterpolator

        path = Path(path)
        if path.is_file() and path.name == "model.json":
            path = path.parent  # the folder's own description file names the folder
        if not path.is_dir():
            raise FacefitError(f"{path} is not a model folder: give the --out folder of `facefit build-model`")
        if (path / "fit.npz").is_file() and not (path / "model.json").is_file():
            raise FacefitError(f"{path} is a `facefit fit` output, not a shape model: give the --out folder of "
                               "`facefit build-model`")
        missing = [f for f in MODEL_FILES if not (path / f).is_file()]
        if missing:
            raise FacefitError(f"model folder {path} is incomplete (no {', '.join(missing)}): build it again with "
                               "`facefit build-model`")
        try:
            meta = json.loads((path / "model.json").read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise FacefitError(f"{path / 'model.json'} is not valid JSON ({exc}): build the model again") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise FacefitError(f"{path} is not a facefit shape model (model.json format "
                               f"{meta.get('format') if isinstance(meta, dict) else None!r}): give the --out folder of "
                               "`facefit build-model`")
        if meta.get("version") != FORMAT_VERSION:
            raise FacefitError(f"{path} is a shape model of format version {meta.get('version')}, this facefit reads "
                               f"version {FORMAT_VERSION}: build it again")
        if check_generic and meta.get("generic_head") != generic_fingerprint():
            raise FacefitError(f"{path} was built on another generic head ({meta.get('generic_head')}, this one is "
                               f"{generic_fingerprint()}): build the model again from fits of this head")
        from ..generic import load_generic_head
        from .anthropometry import measured_points

        try:
            rbf_missing = [r for r in meta["regions"] if not (path / f"rbf_{r}.npz").is_file()]
            if rbf_missing:
                raise FacefitError(f"model folder {path} is incomplete (no rbf_{rbf_missing[0]}.npz): build it again")
            catalog = parse_catalog(meta["catalog"], measured_points(load_generic_head()))
            z = np.load(path / "arrays.npz", allow_pickle=False)
            regions = {}
            for name in meta.get("region_order", list(meta["regions"])):
                r = meta["regions"][name]
                g = lambda k: z[f"{name}.{k}"]  # noqa: E731
                regions[name] = RegionModel(name, g("vertices"), g("mean"), g("basis"), g("eigenvalues"),
                                            float(r["total_variance"]), int(r["components_all"]), g("coefficients"),
                                            g("rows"), RBFInterpolator.load(path / f"rbf_{name}.npz"),
                                            RegionBlend(g("blend_nearest"), g("blend_weight")))
            from .common import model_config

            config = dict(meta["config"])
            now = model_config().to_dict()
            config.update({k: now[k] for k in RUNTIME_KEYS})
            model = cls(catalog, regions, z["measurements"], z["mean_head"], meta["examples"], config,
                        meta.get("excluded"), meta["generic_head"], meta.get("info"))
            n_curves = sum(m.type == "tangential" for m in catalog)
            model._curves = [(z[f"curve{k}.i"], z[f"curve{k}.j"], z[f"curve{k}.t"]) for k in range(n_curves)]
        except (KeyError, ValueError, TypeError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise FacefitError(f"model folder {path} is damaged ({type(exc).__name__}: {exc}): build it again with "
                               "`facefit build-model`") from None
        return model

    # -- summaries ---------------------------------------------------------------------------------
    def summary(self) -> dict:
        """{"regions": {...}, "measurements": {name: {feature, type, unit, landmarks, min, max}}} (model-info --json)."""
        regions = {name: {"vertices": int(len(reg.vertices)), "eigenmeshes": reg.k,
                          "components_all": reg.n_components_all, "variance_kept": round(reg.variance_kept, 4),
                          "measurements": [self.names[j] for j in reg.rows]}
                   for name, reg in self.regions.items()}
        meas = {}
        for j, m in enumerate(self.catalog):
            d = m.to_dict()
            meas[m.name] = {"feature": m.feature, "type": m.type, "unit": m.unit, "landmarks": list(m.landmarks),
                            "label": m.label, "min": round(float(self.measurement_min[j]), 3),
                            "max": round(float(self.measurement_max[j]), 3)}
            for k in ("axis", "plane", "reference"):
                if k in d:
                    meas[m.name][k] = d[k]
        return {"regions": regions, "measurements": meas, "examples": self.n_examples,
                "excluded": len(self.excluded), "generic_head": self.fingerprint}


def _jsonable(obj):
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")
