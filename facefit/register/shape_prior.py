"""A linear shape prior for registration (beyond the paper): the generic head plus a low-dimensional
span of MakeHuman's morph targets (macro details and the face / head folders), restricted to the
generic head's topology and compressed by an SVD, like a 3D morphable model.

Closest-point fitting only fixes a vertex's distance to the scan, not where it sits along the surface:
a template slides. A fit inside this span keeps MakeHuman's own vertex semantics (where the nose, the
lips and the eye corners are), so the coarse fit is right along the surface too; the Laplacian
refinement and the local deformation then take up whatever the span does not cover.

ShapePrior.build(head, folders, ...) -> prior (cached under FACEFIT_HOME/cache, atomic write);
fit_shape_prior(prior, faces, S, surface, cfg, bind_normal_deg, anchors=...) -> PriorFit (the fitted head,
its coefficients and similarity, the last round's mean distance to the scan).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

from ..errors import FacefitError
from ..mesh import apply_transform, procrustes, rotation_from_vector, vertex_normals
from ..threads import in_thread
from .config import PriorConfig


@dataclass
class ShapePrior:
    """mean (n, 3) mm, the generic head; basis (3n, k) float, column j = s_j u_j (the SVD of the target
    deltas times the singular values: a unit coefficient ~ a unit target weight); folders its sources."""

    mean: np.ndarray
    basis: np.ndarray
    folders: tuple
    _free_basis: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, repr=False)

    def similarity_free_basis(self) -> np.ndarray:
        """The basis with the mean's similarity motions projected out (remove_similarity_directions),
        computed once per prior (a QR of (3n, 7) and a (3n, k) product: 0.1 s a fit otherwise)."""
        if self._free_basis is None:
            self._free_basis = remove_similarity_directions(self.basis, self.mean)
        return self._free_basis

    def basis32(self, remove_similarity: bool = True) -> np.ndarray:
        """The (free, or raw) basis as float32, made once per prior: what the fit computes with."""
        key = "_free32" if remove_similarity else "_raw32"
        if key not in self._cache:
            self._cache[key] = (self.similarity_free_basis() if remove_similarity else self.basis).astype(np.float32)
        return self._cache[key]

    @property
    def n_components(self) -> int:
        return self.basis.shape[1]

    def shape(self, coefficients: np.ndarray) -> np.ndarray:
        """(n, 3) head-frame vertices of coefficients (k,)."""
        return self.mean + (self.basis @ coefficients).reshape(-1, 3)

    def save(self, path) -> None:
        """A folder of .npy files (facefit.array_cache): memory-mapped by load. The bases are kept at
        float32 precision (as the compressed cache was), in float64 and as the float32 the fit computes
        with (mapped as they are: no conversion at each start)."""
        from ..array_cache import save_arrays

        raw32, free32 = self.basis.astype(np.float32), self.similarity_free_basis().astype(np.float32)
        save_arrays(path, {"mean": self.mean, "basis": raw32.astype(np.float64), "free_basis": free32.astype(np.float64),
                           "basis32": raw32, "free_basis32": free32, "folders": np.array(self.folders)})

    @classmethod
    def load(cls, path) -> "ShapePrior":
        from ..array_cache import load_arrays

        # plain arrays over the mapped files: np.memmap's indexing costs a Python call each time
        z = {k: np.asarray(v) for k, v in load_arrays(path, ("mean", "basis", "free_basis", "basis32", "free_basis32",
                                                             "folders")).items()}
        prior = cls(z["mean"], z["basis"], tuple(str(f) for f in z["folders"]), z["free_basis"])
        prior._cache.update(_raw32=z["basis32"], _free32=z["free_basis32"])
        return prior

    @classmethod
    def build(cls, head, folders: list[str], components: int, energy: float, targets_half: str = "all",
              targets_split_seed: int = 0) -> "ShapePrior":
        """The prior of the targets in folders (MakeHuman target folders), at most `components` SVD
        components and no more than needed for `energy` of the deltas' squared norm. targets_half
        "a" / "b": one of two disjoint halves of them (makehuman.split_targets, by targets_split_seed)."""
        from .. import makehuman as mh

        names = [t for f in folders for t in mh.list_targets(f)]
        names = list(mh.split_targets(names, targets_half, targets_split_seed))
        if not names:
            raise FacefitError(f"no MakeHuman targets in {folders}: run `facefit assets`, or fix [register.prior] folders")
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


@dataclass(frozen=True)
class PriorFit:
    """A shape prior fit: vertices (n, 3) scan frame, coefficients (k,), similarity (4, 4) scan_from_head,
    mean_mm the last round's mean closest-point distance of the bound vertices (inf without rounds),
    lambda_scale the factor its ridge schedule ran with, report its rounds (output)."""

    vertices: np.ndarray
    coefficients: np.ndarray
    similarity: np.ndarray
    mean_mm: float
    lambda_scale: float
    report: dict
    bounds: "DistanceBounds | None" = None  # what the fit learnt of each vertex's distance to the scan: the next fit starts with it


@dataclass(frozen=True)
class DistanceBounds:
    """Lower bounds on the distance from each generic-head vertex to the scan: the vertex at at (n, 3)
    was at least distance (n,) from the scan surface (-inf: nothing known). A vertex moved by r from
    there is at least distance - r from it (the distance to a surface changes no faster than the point
    moves), so bind_near does not ask the scan for one that cannot come within reach."""

    at: np.ndarray
    distance: np.ndarray

    @classmethod
    def from_box(cls, vertices: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> "DistanceBounds":
        """The distance of vertices (n, 3) from the box [lo, hi] (3,) holding the scan: the surface lies
        in its vertices' bounding box, so none of it is nearer (the back of the head off a frontal
        scan, the neck below its edge: the slowest closest-point queries)."""
        outside = np.maximum(np.maximum(lo - vertices, vertices - hi), 0.0)
        return cls(vertices.copy(), np.linalg.norm(outside, axis=1))

    def could_bind(self, vertices: np.ndarray, max_distance: float) -> np.ndarray:
        """(n,) bool: the vertices (n, 3) that may lie within max_distance of the scan."""
        return ~(self.distance - np.linalg.norm(vertices - self.at, axis=1) > max_distance + _BOUND_MARGIN_MM)

    def updated(self, ask: np.ndarray, vertices: np.ndarray, distance: np.ndarray) -> "DistanceBounds":
        """The bounds with the vertices where ask (n,) bool replaced by their positions (a, 3) and
        measured distances (a,)."""
        at, dist = self.at.copy(), self.distance.copy()
        at[ask], dist[ask] = vertices, distance
        return DistanceBounds(at, dist)


_PRIOR_FORMAT = 5  # bump when ShapePrior.build changes: old cache files are then ignored


_LOADED: dict = {}  # {cache path: ShapePrior}, the one prior this process uses


def _prior_cache_path(head, cfg: PriorConfig):
    """FACEFIT_HOME/cache/shape_prior_<key>: a folder of .npy files (array_cache), keyed by what the
    prior is built from (its settings, the generic head's vertices, the format and facefit's version)."""
    import facefit

    from ..assets import facefit_home

    # a half of the targets is its own prior ("all" keeps the key of the full prior's cache file)
    half = [] if cfg.targets_half == "all" else [cfg.targets_half, cfg.targets_split_seed]
    # the head by a digest of its vertices (a sum would miss an edit that keeps it)
    head_key = hashlib.sha256(np.ascontiguousarray(head.vertices, np.float64).tobytes()).hexdigest()[:16]
    key = hashlib.sha256(json.dumps([_PRIOR_FORMAT, list(cfg.folders), cfg.components, cfg.energy,
                                     head.n_vertices, head_key, facefit.__version__, *half]).encode())
    return facefit_home() / "cache" / f"shape_prior_{key.hexdigest()[:16]}"


def load_shape_prior(head, cfg: PriorConfig) -> ShapePrior:
    """The shape prior of the [register.prior] section, built once and cached in FACEFIT_HOME/cache."""
    path = _prior_cache_path(head, cfg)
    if path not in _LOADED:  # a batch worker fits many scans with one prior
        _LOADED.clear()
        _LOADED[path] = _read_or_build(path, head, cfg)
    return _LOADED[path]


def _read_or_build(path, head, cfg: PriorConfig) -> ShapePrior:
    if path.is_dir():
        try:
            return ShapePrior.load(path)
        except (OSError, ValueError, KeyError):
            pass  # a broken cache file is rebuilt
    old = path.with_name(path.name + ".npz")  # the compressed cache of earlier versions: converted once
    if old.is_file():
        try:
            z = np.load(old, allow_pickle=False)
            ShapePrior(z["mean"], z["basis"].astype(np.float64), tuple(str(f) for f in z["folders"]),
                       z["free_basis"].astype(np.float64)).save(path)
            return ShapePrior.load(path)
        except (OSError, ValueError, KeyError):
            pass
    from threadpoolctl import threadpool_limits

    # BLAS on one thread: the SVD's bits change with the thread count (2 threads moved the bases by
    # up to 2e-7), and every fit on this machine inherits the cached prior
    with threadpool_limits(limits=1, user_api="blas"):
        prior = ShapePrior.build(head, list(cfg.folders), cfg.components, cfg.energy, cfg.targets_half,
                                 cfg.targets_split_seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        prior.save(path)  # with the similarity-free basis it computes
    # read back: the run that builds the prior fits with the very arrays (float32-rounded bases) that
    # every later run maps from the cache
    return ShapePrior.load(path)


def similarity_jacobian(X: np.ndarray, center: np.ndarray) -> np.ndarray:
    """(m, 3, 7) derivative of mu + (1 + ds) Rot(w) (X - mu) + t at zero w.r.t. (t (3), w (3), ds):
    X (m, 3) head-frame points, center (3,) mu. A small similarity about mu, for a joint linear step."""
    a = X - center
    J = np.zeros((len(X), 3, 7))
    J[:, :, :3] = np.eye(3)
    # w x a = -[a]x w
    J[:, 0, 4], J[:, 0, 5] = a[:, 2], -a[:, 1]
    J[:, 1, 3], J[:, 1, 5] = -a[:, 2], a[:, 0]
    J[:, 2, 3], J[:, 2, 4] = a[:, 1], -a[:, 0]
    J[:, :, 6] = a
    return J


def similarity_step(params: np.ndarray, center: np.ndarray) -> np.ndarray:
    """4x4 similarity X -> mu + (1 + ds) Rot(w) (X - mu) + t for params (7,) = (t, w, ds), center (3,) mu."""
    t, w, ds = params[:3], params[3:6], float(params[6])
    R = rotation_from_vector(w)
    T = np.eye(4)
    T[:3, :3] = (1.0 + ds) * R
    T[:3, 3] = center + t - (1.0 + ds) * R @ center
    return T


def remove_similarity_directions(basis: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """basis (3n, k) with the 7 infinitesimal similarity motions of mean (n, 3) projected out: the
    coefficients then cannot take up a uniform scale, a turn or a shift, which the similarity S holds
    (MakeHuman's macro targets grow the whole head: without this, S and c trade scale)."""
    Q, _ = np.linalg.qr(similarity_jacobian(mean, mean.mean(0)).reshape(-1, 7))
    return basis - Q @ (Q.T @ basis)


def weighted_normal_equations(A: np.ndarray, w: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A^T W A, A^T W b) in float64 for rows A (m, k), weights w (m,) >= 0 and targets b (m,), the
    products in float32: they are the prior fit's cost, float32 halves it, and the ridge keeps the
    solve far from float32's round-off."""
    sw = np.sqrt(w)
    Aw = (A * sw[:, None]).astype(np.float32)
    return (Aw.T @ Aw).astype(np.float64), (Aw.T @ (b * sw).astype(np.float32)).astype(np.float64)


def nearest_vertex_planes(vertices: np.ndarray, vertex_normal: np.ndarray, points: np.ndarray, normals: np.ndarray,
                          max_distance: float, max_normal_deg: float):
    """The scan points (k, 3) with unit normals (k, 3) gathered at their nearest model vertex (vertices
    (n, 3), unit normals (n, 3)) within max_distance and max_normal_deg: one mean plane per vertex (the
    scan's normals barely vary within a vertex's cell; a third of the rows of one per point). Returns
    (vertex indices (u,), plane normals (u, 3), plane points (u, 3), scan points per vertex (u,))."""
    from scipy.spatial import cKDTree

    dq, iq = cKDTree(vertices).query(points, distance_upper_bound=max_distance)
    near = np.isfinite(dq)
    iq, points, normals = iq[near], points[near], normals[near]
    agree = (vertex_normal[iq] * normals).sum(1) > np.cos(np.radians(max_normal_deg))
    iq, points, normals = iq[agree], points[agree], normals[agree]
    uq, inv, cnt = np.unique(iq, return_inverse=True, return_counts=True)
    Nm = np.stack([np.bincount(inv, normals[:, j], len(uq)) for j in range(3)], 1)
    Nm /= np.maximum(np.linalg.norm(Nm, axis=1, keepdims=True), 1e-12)
    Pm = np.stack([np.bincount(inv, points[:, j], len(uq)) for j in range(3)], 1) / cnt[:, None]
    return uq, Nm, Pm, cnt


# a distance bound this much over the limit is trusted (the closest points are found in float32: ~1e-5 mm)
_BOUND_MARGIN_MM = 1e-3


def bind_near(surface, vertices: np.ndarray, normals: np.ndarray, max_distance: float, max_normal_deg: float,
              bounds: DistanceBounds) -> tuple[dict, DistanceBounds]:
    """local.bind_vertices of vertices (n, 3) with unit normals (n, 3), asking the scan only for those
    that may bind (bounds.could_bind: lower bounds on the same vertices' distances). One that cannot
    bind gets bound False, distance inf, point and normal NaN (as none of them binds). Returns (the
    dict, bounds updated with the distances measured)."""
    from .local import bind_vertices

    ask = bounds.could_bind(vertices, max_distance)
    if ask.all():
        c = bind_vertices(surface, vertices, normals, max_distance, max_normal_deg)
        return c, DistanceBounds(vertices.copy(), c["distance"].copy())
    part = bind_vertices(surface, vertices[ask], normals[ask], max_distance, max_normal_deg)
    n = len(vertices)
    c = {"point": np.full((n, 3), np.nan), "distance": np.full(n, np.inf), "normal": np.full((n, 3), np.nan),
         "border": np.zeros(n, bool), "bound": np.zeros(n, bool),
         "uv": None if part["uv"] is None else np.full((n, 2), np.nan)}
    for key, value in part.items():
        if value is not None:
            c[key][ask] = value
    return c, bounds.updated(ask, vertices[ask], part["distance"])


def fit_shape_prior(prior: ShapePrior, faces: np.ndarray, S: np.ndarray, surface, cfg: PriorConfig,
                    bind_normal_deg: float, anchors: dict[int, np.ndarray] | None = None,
                    vertex_weight: np.ndarray | None = None, coefficients: np.ndarray | None = None,
                    first_round: int = 0, anchor_weight: float | None = None, scan_points=None,
                    lambda_scale: float = 1.0, bounds: DistanceBounds | None = None) -> PriorFit:
    """Fit prior coefficients and the similarity S (4x4 head -> scan) to the scan surface.

    Rounds (cfg.lambdas x lambda_scale, cfg.max_mm): closest points of the current model (bound: not on
    a border, near, normals agreeing within bind_normal_deg), then the coefficients c minimising
        sum_i w_i (n_i . (S x_i(c) - p_i))^2 + point_weight |S x_i(c) - p_i|^2
        + anchor_weight sum_a |S x_a(c) - t_a|^2 + lambda |c|^2
        + symmetric_weights sum_q (m_q . (S x_j(q)(c) - q))^2   (scan points q, nearest vertex j(q))
    (point-to-plane: the model slides along the surface as its span dictates), then S by Umeyama.
    With joint_similarity, a small similarity step of S (shift, turn, uniform scale; capped by
    scale_step_max / rotation_step_max_deg) is solved with c in the same linear system,
    unpenalised, and (remove_similarity) the basis has the mean's similarity motions projected
    out, so a scale the rigid stage got wrong goes to S instead of being traded against c.
    anchors {head vertex: (3,) scan position}; vertex_weight (n,) down-weights vertices (neck).
    coefficients (k,) and first_round continue an earlier fit (its coefficients, from that round of
    lambdas on); anchor_weight overrides cfg.anchor_weight (points found on the scan, not given).
    scan_points (a rigid.PointSet of scan samples with outward normals m_q) adds the scan -> model rows.
    bounds: an earlier fit's PriorFit.bounds on the same surface (None: from the scan's bounding box);
    they only skip queries of vertices that cannot bind, the fit is the same without them.
    Returns the PriorFit."""
    n = len(prior.mean)
    # float32: the fit reads the (3n, k) basis a few times per update, and memory traffic is its cost
    B = prior.basis32(cfg.remove_similarity).reshape(n, 3, -1)
    B2 = B.reshape(3 * n, -1)

    def shape(coef: np.ndarray) -> np.ndarray:
        return prior.mean + (B2 @ coef.astype(np.float32)).reshape(-1, 3)

    k = prior.n_components
    c = np.zeros(k) if coefficients is None else np.asarray(coefficients, np.float64).copy()
    vw = np.ones(n) if vertex_weight is None else np.asarray(vertex_weight, np.float64)
    if cfg.vertices and cfg.vertices < n:
        # a fixed random subset carries the data term: k coefficients need a few thousand rows, not all
        keep = np.zeros(n, bool)
        keep[np.random.default_rng(0).choice(n, cfg.vertices, replace=False)] = True
        vw = np.where(keep, vw, 0.0)
    sel = np.nonzero(vw > 0)[0]
    Bs = B[sel]
    anchors = anchors or {}
    # the given points are the user's: much heavier than one closest-point row, so the span places the
    # face around them (the RBF warp and the pinning then make them exact)
    aw = cfg.anchor_weight if anchor_weight is None else float(anchor_weight)
    a_idx = np.array(list(anchors), np.int64)
    a_pos = np.array([anchors[i] for i in a_idx]).reshape(-1, 3)
    joint = bool(cfg.joint_similarity)
    max_ds = float(cfg.scale_step_max)
    max_dw = np.deg2rad(float(cfg.rotation_step_max_deg))
    rounds = []
    mean_mm = float("inf")
    # a coarse partial scan's stiffer schedule is lambda_scale x the configured one
    schedule = list(zip([lambda_scale * float(v) for v in cfg.lambdas], cfg.max_mm, cfg.symmetric_weights))
    if bounds is None:
        bounds = DistanceBounds.from_box(apply_transform(S, shape(c)), *surface.bounding_box())
    known = DistanceBounds(bounds.at[sel], bounds.distance[sel])  # the data vertices'
    for lam, dmax, sym_w in schedule[first_round:]:
        for _ in range(cfg.inner):
            X = shape(c)
            V = apply_transform(S, X)
            vn = vertex_normals(V, faces)
            c_, known = bind_near(surface, V[sel], vn[sel], dmax, bind_normal_deg, known)
            ok = c_["bound"]
            if ok.sum() < cfg.min_bound_vertices and not len(a_idx):
                raise FacefitError(f"no face found: only {int(ok.sum())} generic-head vertices are near the scan: "
                                   "the alignment is wrong or the scan is not a face")
            s = float(np.cbrt(np.linalg.det(S[:3, :3])))
            R = S[:3, :3] / s
            Sinv = np.linalg.inv(S)
            # work in the head frame: targets and normals taken back through S (distances / s)
            # the similarity's 7 parameters are solved with c, unpenalised: a uniform scale that the
            # rigid stage got wrong is taken up by S, not paid for by the ridge on c, and the
            # point-to-plane step determines it in a few rounds (Umeyama on closest points creeps)
            mu = X[sel][ok].mean(0) if joint else None
            n_rows = int(ok.sum())

            def scan_rows(X=X, vn=vn, R=R, Sinv=Sinv, s=s, dmax=dmax, sym_w=sym_w, mu=mu, n_rows=n_rows):
                # scan -> model: every scan point near the model pulls its nearest model vertex. On a
                # partial (frontal) scan the model -> scan rows alone let the model shrink or slide
                # (a smaller face further forward fits as well); the scan's own extent forbids it
                uq, Nm, Pm, cnt = nearest_vertex_planes(X, vn @ R, apply_transform(Sinv, scan_points.points),
                                                        scan_points.normals @ R, dmax / s, bind_normal_deg)
                As = np.einsum("mj,mjk->mk", Nm, B[uq])
                if joint:
                    As = np.concatenate([As, np.einsum("mj,mjk->mk", Nm, similarity_jacobian(X[uq], mu))], 1)
                bs = -(Nm * (prior.mean[uq] - Pm)).sum(1)
                ws = cnt * (sym_w * n_rows / max(int(cnt.sum()), 1))  # the two directions weigh alike in all
                return weighted_normal_equations(As, ws, bs)

            # the two directions' rows are independent: the scan's in a thread (NumPy, the KD-tree and
            # BLAS run outside the GIL), summed in the same order as ever
            scan_side = in_thread(scan_rows) if scan_points is not None and sym_w > 0 else None
            P = apply_transform(Sinv, c_["point"][ok])
            Nn = c_["normal"][ok] @ R
            w = vw[sel][ok]
            Bi = Bs[ok]                                   # (m, 3, k)
            r0 = prior.mean[sel][ok] - P                  # (m, 3) residual of the mean shape
            An = np.einsum("mj,mjk->mk", Nn, Bi)          # point-to-plane rows (m, k)
            if joint:
                Js = similarity_jacobian(X[sel][ok], mu)
                An = np.concatenate([An, np.einsum("mj,mjk->mk", Nn, Js)], 1)
            bn = -(Nn * r0).sum(1)
            M, rhs = weighted_normal_equations(An, w, bn)
            if scan_side is not None:
                Ms, rs = scan_side.result()
                M += Ms
                rhs += rs
            pw = cfg.point_weight
            if pw > 0:
                Bf = Bi.reshape(-1, k)
                if joint:
                    Bf = np.concatenate([Bf, Js.reshape(-1, 7)], 1)
                wf = np.repeat(w, 3) * pw
                M += (Bf * wf[:, None]).T @ Bf
                rhs += (Bf * wf[:, None]).T @ (-r0.ravel())
            if len(a_idx):
                Pa = apply_transform(Sinv, a_pos)
                Ba = B[a_idx].reshape(-1, k)
                if joint:
                    Ba = np.concatenate([Ba, similarity_jacobian(X[a_idx], mu).reshape(-1, 7)], 1)
                ra = (prior.mean[a_idx] - Pa).ravel()
                M += aw * Ba.T @ Ba
                rhs += aw * Ba.T @ (-ra)
            if joint:
                ridge = np.full(k + 7, lam)
                ridge[k:] = 1e-9 * np.trace(M[k:, k:])  # the similarity is free (a guard only)
                sol = np.linalg.solve(M + np.diag(ridge), rhs)
                c, d = sol[:k], sol[k:]
                # the linear step is exact only for small moves: cap it, the next update goes on
                d[6] = np.clip(d[6], -max_ds, max_ds)
                nw = float(np.linalg.norm(d[3:6]))
                if nw > max_dw:
                    d[3:6] *= max_dw / nw
                S = S @ similarity_step(d, mu)
                continue
            c = np.linalg.solve(M + lam * np.eye(k), rhs)
            # then the similarity onto the same correspondences (the prior's shape moved the face)
            X = shape(c)
            src = np.concatenate([X[sel][ok], X[a_idx]]) if len(a_idx) else X[sel][ok]
            dst = np.concatenate([c_["point"][ok], a_pos]) if len(a_idx) else c_["point"][ok]
            ww = np.concatenate([w, np.full(len(a_idx), aw)]) if len(a_idx) else w
            S = procrustes(src, dst, scale=True, weights=ww)
        mean_mm = float(c_["distance"][ok].mean())
        rounds.append({"lambda": lam, "bound": int(ok.sum()), "norm": float(np.linalg.norm(c)), "mean_mm": mean_mm})
    V = apply_transform(S, shape(c))
    if not np.isfinite(V).all():
        raise FacefitError("the shape-prior fit diverged (NaN): check the scan for degenerate geometry")
    return PriorFit(V, c, S, mean_mm, lambda_scale, {"rounds": rounds, "components": k},
                    bounds.updated(sel, known.at, known.distance))
