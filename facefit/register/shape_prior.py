"""A linear shape prior for registration (beyond the paper): the generic head plus a low-dimensional
span of MakeHuman's morph targets (macro details and the face / head folders), restricted to the
generic head's topology and compressed by an SVD, like a 3D morphable model.

Closest-point fitting only fixes a vertex's distance to the scan, not where it sits along the surface:
a template slides. A fit inside this span keeps MakeHuman's own vertex semantics (where the nose, the
lips and the eye corners are), so the coarse fit is right along the surface too; the Laplacian
refinement and the local deformation then take up whatever the span does not cover.

ShapePrior.build(head, folders, ...) -> prior (cached under FACEFIT_HOME/cache, atomic write);
fit_shape_prior(prior, vertices_head, S, surface, cfg, anchors) -> coefficients and the fitted head.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np

from ..errors import FacefitError
from ..mesh import apply_transform, vertex_normals


@dataclass
class ShapePrior:
    """mean (n, 3) mm, the generic head; basis (3n, k) float, column j = s_j u_j (the SVD of the target
    deltas times the singular values: a unit coefficient ~ a unit target weight); folders its sources."""

    mean: np.ndarray
    basis: np.ndarray
    folders: tuple

    @property
    def n_components(self) -> int:
        return self.basis.shape[1]

    def shape(self, coefficients: np.ndarray) -> np.ndarray:
        """(n, 3) head-frame vertices of coefficients (k,)."""
        return self.mean + (self.basis @ coefficients).reshape(-1, 3)

    def save(self, path) -> None:
        from ..pipeline.cache import atomic_path

        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, mean=self.mean, basis=self.basis.astype(np.float32), folders=np.array(self.folders))

    @classmethod
    def load(cls, path) -> "ShapePrior":
        z = np.load(path, allow_pickle=False)
        return cls(z["mean"], z["basis"].astype(np.float64), tuple(str(f) for f in z["folders"]))

    @classmethod
    def build(cls, head, folders: list[str], components: int, energy: float) -> "ShapePrior":
        """The prior of the targets in folders (MakeHuman target folders), at most `components` SVD
        components and no more than needed for `energy` of the deltas' squared norm."""
        from .. import makehuman as mh

        names = [t for f in folders for t in mh.list_targets(f)]
        if not names:
            raise FacefitError(f"no MakeHuman targets in {folders}: run `facefit assets`, or fix [register] prior_folders")
        n_base = head.weights.shape[1]
        cols = []
        for name in names:
            idx, delta = mh.load_target(name)
            if not len(idx):
                continue
            d = np.zeros((n_base, 3))
            d[idx] = delta
            hd = np.asarray(head.weights @ d)
            if np.abs(hd).max() > 1e-6:  # targets that do not move the head (legs, hands) are dropped
                cols.append(hd.ravel())
        D = np.stack(cols, 1)
        # unscaled: a coefficient vector c = V^T w has |c| = |w| (w the target weights), so a ridge on
        # c is a Gaussian prior on the slider weights themselves
        U, s, _ = np.linalg.svd(D, full_matrices=False)
        keep = int(np.searchsorted(np.cumsum(s ** 2) / (s ** 2).sum(), energy) + 1)
        keep = min(keep, int((s > 1e-6 * s[0]).sum()))  # the rank: no directions of numerical noise
        keep = max(1, min(keep, components))
        return cls(head.vertices.copy(), U[:, :keep] * s[:keep], tuple(folders))


_PRIOR_FORMAT = 3  # bump when ShapePrior.build changes: old cache files are then ignored


def load_shape_prior(head, cfg: dict) -> ShapePrior:
    """The shape prior for [register] prior_* settings, built once and cached in FACEFIT_HOME/cache."""
    from ..assets import facefit_home
    import facefit

    key = hashlib.sha256(json.dumps([_PRIOR_FORMAT, cfg["prior_folders"], cfg["prior_components"], cfg["prior_energy"],
                                     head.n_vertices, float(head.vertices.sum()), facefit.__version__]).encode())
    path = facefit_home() / "cache" / f"shape_prior_{key.hexdigest()[:16]}.npz"
    if path.is_file():
        try:
            return ShapePrior.load(path)
        except (OSError, ValueError, KeyError):
            pass  # a broken cache file is rebuilt
    prior = ShapePrior.build(head, list(cfg["prior_folders"]), cfg["prior_components"], cfg["prior_energy"])
    path.parent.mkdir(parents=True, exist_ok=True)
    prior.save(path)
    return prior


def _umeyama(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    """4x4 weighted least-squares similarity taking src (m, 3) onto dst (m, 3), weights w (m,)."""
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd((b * w[:, None]).T @ a)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = U @ D @ Vt
    s = float((S * np.diag(D)).sum() / max(float(w @ (a * a).sum(1)), 1e-300))
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T


def fit_shape_prior(prior: ShapePrior, faces: np.ndarray, S: np.ndarray, surface, cfg: dict,
                    anchors: dict[int, np.ndarray] | None = None, vertex_weight: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Fit prior coefficients and the similarity S (4x4 head -> scan) to the scan surface.

    Rounds (prior_lambdas, prior_max_mm): closest points of the current model (bound: not on a border,
    near, normals agreeing), then the coefficients c minimising
        sum_i w_i (n_i . (S x_i(c) - p_i))^2 + point_weight |S x_i(c) - p_i|^2
        + prior_anchor_weight sum_a |S x_a(c) - t_a|^2 + lambda |c|^2
    (point-to-plane: the model slides along the surface as its span dictates), then S by Umeyama.
    anchors {head vertex: (3,) scan position}; vertex_weight (n,) down-weights vertices (neck).
    Returns (vertices (n, 3) scan frame, coefficients (k,), S (4, 4), report)."""
    from .local import bind_vertices

    n = len(prior.mean)
    B = prior.basis.reshape(n, 3, -1)
    k = prior.n_components
    c = np.zeros(k)
    vw = np.ones(n) if vertex_weight is None else np.asarray(vertex_weight, np.float64)
    if cfg["prior_vertices"] and cfg["prior_vertices"] < n:
        # a fixed random subset carries the data term: k coefficients need a few thousand rows, not all
        keep = np.zeros(n, bool)
        keep[np.random.default_rng(0).choice(n, cfg["prior_vertices"], replace=False)] = True
        vw = np.where(keep, vw, 0.0)
    sel = np.nonzero(vw > 0)[0]
    Bs = B[sel]
    anchors = anchors or {}
    # the given points are the user's: much heavier than one closest-point row, so the span places the
    # face around them (the RBF warp and the pinning then make them exact)
    aw = cfg.get("prior_anchor_weight", cfg["anchor_weight"])
    a_idx = np.array(list(anchors), np.int64)
    a_pos = np.array([anchors[i] for i in a_idx]).reshape(-1, 3)
    rounds = []
    for lam, dmax in zip(cfg["prior_lambdas"], cfg["prior_max_mm"]):
        for _ in range(cfg["prior_inner"]):
            X = prior.shape(c)
            V = apply_transform(S, X)
            c_ = bind_vertices(surface, V[sel], vertex_normals(V, faces)[sel], dmax, cfg["bind_normal_deg"])
            ok = c_["bound"]
            if ok.sum() < 50 and not len(a_idx):
                raise FacefitError(f"only {int(ok.sum())} generic-head vertices are near the scan: "
                                   "the alignment is wrong or the scan is not a face")
            s = float(np.cbrt(np.linalg.det(S[:3, :3])))
            R = S[:3, :3] / s
            Sinv = np.linalg.inv(S)
            # work in the head frame: targets and normals taken back through S (distances / s)
            P = apply_transform(Sinv, c_["point"][ok])
            Nn = c_["normal"][ok] @ R
            w = vw[sel][ok]
            Bi = Bs[ok]                                   # (m, 3, k)
            r0 = prior.mean[sel][ok] - P                  # (m, 3) residual of the mean shape
            An = np.einsum("mj,mjk->mk", Nn, Bi)          # point-to-plane rows (m, k)
            bn = -(Nn * r0).sum(1)
            sw = np.sqrt(w)
            M = (An * (sw * sw)[:, None]).T @ An
            rhs = (An * (sw * sw)[:, None]).T @ bn
            pw = cfg["prior_point_weight"]
            if pw > 0:
                Bf = Bi.reshape(-1, k)
                wf = np.repeat(w, 3) * pw
                M += (Bf * wf[:, None]).T @ Bf
                rhs += (Bf * wf[:, None]).T @ (-r0.ravel())
            if len(a_idx):
                Pa = apply_transform(Sinv, a_pos)
                Ba = B[a_idx].reshape(-1, k)
                ra = (prior.mean[a_idx] - Pa).ravel()
                M += aw * Ba.T @ Ba
                rhs += aw * Ba.T @ (-ra)
            m = float(w.sum())
            c = np.linalg.solve(M + lam * np.eye(k), rhs)
            # then the similarity onto the same correspondences (the prior's shape moved the face)
            X = prior.shape(c)
            src = np.concatenate([X[sel][ok], X[a_idx]]) if len(a_idx) else X[sel][ok]
            dst = np.concatenate([c_["point"][ok], a_pos]) if len(a_idx) else c_["point"][ok]
            ww = np.concatenate([w, np.full(len(a_idx), aw)]) if len(a_idx) else w
            S = _umeyama(src, dst, ww)
        rounds.append({"lambda": lam, "bound": int(ok.sum()), "norm": float(np.linalg.norm(c)),
                       "mean_mm": float(c_["distance"][ok].mean())})
    V = apply_transform(S, prior.shape(c))
    if not np.isfinite(V).all():
        raise FacefitError("the shape-prior fit diverged (NaN): check the scan for degenerate geometry")
    return V, c, S, {"rounds": rounds, "components": k}
