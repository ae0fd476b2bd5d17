"""Filling the cylindrical texture (paper section 6.2, Eq. 14-15), vectorised, and what goes beyond it.

Texels: the texture mesh (the generic head's cylindrical face uv, cylinder.py) is rasterised once
(Embree); a texel is a face and barycentric coordinates, so its point on the fitted surface is
exact, and is what a renderer shows there. The texel reads the scan's colour image where the scan
lies: one Embree ray along the fitted surface's normal (the scan's closest point where it misses),
within lookup_max_mm; the scan's own triangle and texture coordinates there, then a bilinear sample
of the image. That is the paper's case 1 (all corners bound) and the textured texels T_i of case 2;
a texel of the scalp whose colour fails the forehead test (binding.py) has no pixel, nor do the
cap_margin_texels around such texels, the specks an opening of the seen scalp removes, and the
seen_erosion_texels along the scan's rim.

Vertices: bound vertices of skin colour take the image's colour; the others are coloured by the
paper's rounds of propagation (Eq. 14, cos-weighted over the generic mesh's edge lengths), tend to
the subject's median skin tone with their distance in rounds, and are smoothed
(smooth_unseen_iterations, the bound vertices fixed) to remove the rounds' streaks. Texels without
a pixel (T_c of case 2, and case 3) interpolate the vertex colours (Eq. 15).

Beyond the paper: unseen texels get the subject's own skin texture (random-phase noise with the
direction-averaged spectrum of a seen skin patch's fine detail, periodic, so it has no seams and
wraps across u), and the seen/filled border is blended in the gradient domain: the filled texels
keep their own gradients and take a screened membrane correction that meets the seen colours at
the border, solved at 1/blend_coarse resolution and refined at full resolution in a band along the
border; the seen texels nearest the border cross-fade into the synthesised texture. The membrane's
grid wraps in u, so the u seam is continuous too.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np
import scipy.sparse as sp

from ..errors import FacefitError
from ..mesh import Mesh, edges_unique
from .binding import Binding, feature_vertices, sample_image
from .cylinder import cylinder_axes, cylindrical_coordinates, cylindrical_face_uv, rasterize_face_uv

# --------------------------------------------------------------------------------------------
# the texture layout (the same for every head)


@dataclass(frozen=True)
class TextureLayout:
    """The cylindrical texture of the generic topology: face_uv (m, 3, 2) per corner; width, height;
    texel_face (height*width,) int the face under each texel (-1 none), texel_bary (height*width, 3);
    derived once: cov_idx (k,) the covered texels' flat indices, tface (k,) and tbary (k, 3) theirs,
    nearest (height*width,) each texel's nearest covered texel, feature (height*width,) bool texels
    of the eyes, nose and mouth regions, socket (height*width,) bool texels of the closed eye
    sockets (faces of the eyes region behind the eye corners, where the scanned eyeballs are not)."""

    face_uv: np.ndarray
    width: int
    height: int
    texel_face: np.ndarray
    texel_bary: np.ndarray
    cov_idx: np.ndarray = None
    tface: np.ndarray = None
    tbary: np.ndarray = None
    nearest: np.ndarray = None
    feature: np.ndarray = None
    socket: np.ndarray = None

    @property
    def covered(self) -> np.ndarray:
        return self.texel_face >= 0


def _derived(face_uv, width, height, face, bary, head) -> TextureLayout:
    from scipy.ndimage import distance_transform_edt

    cov = face >= 0
    _, (ri, ci) = distance_transform_edt(~cov.reshape(height, width), return_indices=True)
    feature = np.zeros(height * width, bool)
    feature[cov] = feature_vertices(head)[head.faces].any(1)[face[cov]]
    socket = np.zeros(height * width, bool)
    socket[cov] = socket_faces(head)[face[cov]]
    idx = np.flatnonzero(cov)
    return TextureLayout(face_uv, width, height, face, bary, idx, face[idx], bary[idx], (ri * width + ci).ravel(), feature,
                         socket)


def socket_faces(head, depth_mm: float = 3.0, half_height_mm: float = 9.0) -> np.ndarray:
    """(m,) bool: the generic head's faces inside an eye opening (between the eye's corners en, ex
    sideways, within half_height_mm of their height) and wholly more than depth_mm behind them, in
    front of the tragions (head frame): the closed eye sockets, some 5-30 mm behind a scan's
    eyeballs (not the back of the skull, which lies behind the eyes too)."""
    T = head.head_frame()
    P = head.vertices @ T[:3, :3].T + T[:3, 3]
    lm = head.points("landmarks")
    out = np.zeros(len(head.faces), bool)
    C = P[head.faces].mean(1)
    zmax = P[head.faces][:, :, 2].max(1)
    for side in ("l", "r"):
        en, ex = P[lm[f"en_{side}"]], P[lm[f"ex_{side}"]]
        lo, hi = min(en[0], ex[0]), max(en[0], ex[0])
        y = 0.5 * (en[1] + ex[1])
        out |= ((C[:, 0] > lo) & (C[:, 0] < hi) & (np.abs(C[:, 1] - y) < half_height_mm)
                & (zmax < min(en[2], ex[2]) - depth_mm) & (C[:, 2] > 0.0))
    return out


def _eyes_mouth(head, faces: np.ndarray) -> np.ndarray:
    """(m,) bool: faces with a corner in the generic head's eyes or mouth region (the lids, lashes,
    lips: not skin of the face's slowly varying albedo; the nose is, and its shading matters)."""
    on = np.zeros(head.n_vertices, bool)
    for name in ("eyes", "mouth"):
        try:
            on[head.region(name)] = True
        except FacefitError:
            pass
    return on[faces].any(1)


def ear_faces(head) -> np.ndarray:
    """(m,) bool: the generic head's faces with all three corners on an ear (GenericHead.ear_vertices)."""
    on_ear = np.zeros(head.n_vertices, bool)
    on_ear[np.concatenate([head.ear_vertices("l"), head.ear_vertices("r")])] = True
    return on_ear[head.faces].all(1)


def texture_layout(cfg, head=None) -> TextureLayout:
    """The layout for [texture] width/height/v_margin (cached per process and configuration)."""
    return _layout(int(cfg.width), int(cfg.height), float(cfg.v_margin), cfg)


def overlap_priority(head) -> np.ndarray:
    """(m,) float for rasterize_face_uv: where the generic head's faces overlap in the cylinder (ears,
    the underside of the chin and nose), the skull and skin further from the axis win: the ears have
    their own texture, and the outer sheet is the one seen."""
    _, _, radius = cylindrical_coordinates(head.vertices, cylinder_axes(head.vertices))
    return radius[head.faces].mean(1) / max(float(radius.max()), 1e-9) + np.where(ear_faces(head), 0.0, 1.0)


_LAYOUT_ARRAYS = ("texel_face", "texel_bary", "cov_idx", "tface", "tbary", "nearest", "feature", "socket")


@lru_cache(maxsize=4)
def _layout(width: int, height: int, v_margin: float, cfg) -> TextureLayout:
    """Computed once per generic head and size (the raster 0.5 s, the derived arrays 0.1 s and
    scipy.ndimage's import 0.1 s) and kept in $FACEFIT_HOME/cache as a folder of .npy files,
    memory-mapped when read (0.01 s: array_cache.py)."""
    import hashlib

    from ..array_cache import load_arrays, save_arrays
    from ..assets import facefit_home
    from ..generic import load_generic_head

    head = load_generic_head()
    face_uv = cylindrical_face_uv(head.vertices, head.faces, cfg)
    code = hashlib.sha256(face_uv.tobytes() + head.faces.tobytes() + f"{width}x{height}".encode()
                          + open(__file__, "rb").read()).hexdigest()[:16]
    cache = facefit_home() / "cache" / f"texture_layout_{code}"
    try:
        a = load_arrays(cache, _LAYOUT_ARRAYS)
        return TextureLayout(face_uv, width, height, *(a[n] for n in _LAYOUT_ARRAYS))
    except (OSError, ValueError):
        pass  # not made yet (or damaged): made again below
    face, bary = rasterize_face_uv(face_uv, width, height, overlap_priority(head))
    layout = _derived(face_uv, width, height, face, bary, head)
    try:
        save_arrays(cache, {n: getattr(layout, n) for n in _LAYOUT_ARRAYS})
    except OSError:
        pass  # a read-only cache: computed again next time
    return layout


# --------------------------------------------------------------------------------------------
# the scan's colour at points of the fitted surface


@dataclass(frozen=True)
class ScanLookup:
    """The scan's surface for texel lookups: an Embree scene of its triangles (or a k-d tree of its
    points), its per-vertex uv (n, 2) and colour image."""

    mesh: Mesh
    scene: object
    image: np.ndarray
    corner_uv: np.ndarray | None = None

    @classmethod
    def build(cls, scan: Mesh, image: np.ndarray, corner_uv: np.ndarray | None = None) -> "ScanLookup":
        """corner_uv (m, 3, 2): the scan's uv per face corner, where its vertices have several
        (two photographs side by side: a vertex on their seam has one uv in each); default the
        per-vertex scan.uv."""
        import open3d as o3d

        if scan.uv is None and corner_uv is None:
            raise FacefitError("the scan has no texture coordinates: give a scan with uv into its colour image")
        if scan.is_point_cloud:
            from scipy.spatial import cKDTree

            return cls(scan, cKDTree(scan.vertices), image)
        if corner_uv is not None and corner_uv.shape != (len(scan.faces), 3, 2):
            corner_uv = None
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(scan.vertices.astype(np.float32), scan.faces.astype(np.uint32))
        return cls(scan, scene, image, corner_uv)

    def uv_at(self, points: np.ndarray, normals: np.ndarray | None = None,
              reach: float = np.inf, normals_out: list | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(uv (k, 2), distance (k,) mm) of the scan's point for each of points (k, 3) on the fitted
        surface: where the line along the surface's normals (k, 3) meets the scan within reach mm
        (one Embree ray each, the fast path), else the scan's closest point. The uv are the scan's
        own triangle's, interpolated barycentrically (a triangle across a cylindrical image's u
        wrap is unwrapped first). normals_out: a list that gets the scan's own unit normals (k, 3)
        there (its vertex normals interpolated; None for a point cloud)."""
        import open3d as o3d

        P = np.asarray(points, np.float64)
        if len(P) == 0:
            if normals_out is not None:
                normals_out.append(np.zeros((0, 3)))
            return np.zeros((0, 2)), np.zeros(0)
        if self.mesh.is_point_cloud:
            d, j = self.scene.query(P)
            if normals_out is not None:
                normals_out.append(None)
            return self.mesh.uv[j], d
        prim = np.zeros(len(P), np.int64)
        buv = np.zeros((len(P), 2))
        dist = np.full(len(P), np.inf)
        todo = np.arange(len(P))
        if normals is not None and np.isfinite(reach):
            n = np.asarray(normals, np.float64)
            rays = np.concatenate([P - reach * n, n], 1).astype(np.float32)
            ans = self.scene.cast_rays(o3d.core.Tensor(rays))
            t = ans["t_hit"].numpy().astype(np.float64)
            hit = np.isfinite(t) & (t <= 2.0 * reach)
            prim[hit] = ans["primitive_ids"].numpy()[hit]
            buv[hit] = ans["primitive_uvs"].numpy()[hit]
            dist[hit] = np.abs(t[hit] - reach)
            todo = np.flatnonzero(~hit)
        if len(todo):
            ans = self.scene.compute_closest_points(o3d.core.Tensor(P[todo].astype(np.float32)))
            prim[todo] = ans["primitive_ids"].numpy()
            buv[todo] = ans["primitive_uvs"].numpy()
            dist[todo] = np.linalg.norm(ans["points"].numpy().astype(np.float64) - P[todo], axis=1)
        tri_uv = (self.mesh.uv[self.mesh.faces[prim]] if self.corner_uv is None else self.corner_uv[prim]).copy()
        u = tri_uv[:, :, 0]
        wrap = (u.max(1) - u.min(1)) > 0.5
        u[wrap] = np.where(u[wrap] < 0.5, u[wrap] + 1.0, u[wrap])
        bary = np.stack([1.0 - buv[:, 0] - buv[:, 1], buv[:, 0], buv[:, 1]], 1)
        uv = bary[:, 0:1] * tri_uv[:, 0]  # the einsum kc,kcj->kj, summed in the same order
        uv += bary[:, 1:2] * tri_uv[:, 1]
        uv += bary[:, 2:3] * tri_uv[:, 2]
        uv[:, 0] = np.mod(uv[:, 0], 1.0)
        if normals_out is not None:
            n = interpolate(bary, self.vertex_normals, self.mesh.faces[prim])
            normals_out.append(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12))
        return uv, dist

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """(n, 3) the scan's area-weighted unit vertex normals, computed once per lookup."""
        return self.mesh.vertex_normals()


# --------------------------------------------------------------------------------------------
# vertex colours (Eq. 14)


def edge_weights(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """(n, n) symmetric sparse Eq. 14 weights cos(d_i / d_max * pi / 2) over the mesh's edges (d_i
    the edge's 3D length on vertices (n, 3), d_max the longest edge)."""
    e = edges_unique(faces)
    d = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    w = np.cos(d / max(float(d.max()), 1e-12) * np.pi / 2.0)
    w = np.maximum(w, 1e-6)  # the longest edge itself still counts a little
    n = len(vertices)
    return sp.csr_matrix((np.concatenate([w, w]), (np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]]))),
                         shape=(n, n))


def propagate_colours(colours: np.ndarray, known: np.ndarray, weights: sp.csr_matrix,
                      max_rounds: int = 10000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's rounds (Eq. 14): every uncoloured vertex with coloured one-ring neighbours takes
    their cos-weighted mean, round after round, until no vertex changes. colours (n, 3), known (n,)
    bool, weights (n, n) (edge_weights). Returns (colours (n, 3), coloured (n,) bool, round (n,) int:
    the round that coloured each vertex, 0 for the known ones, -1 for those never reached)."""
    C = np.where(known[:, None], colours, 0.0)
    have = known.copy()
    round_of = np.where(known, 0, -1)
    rounds = 0
    while rounds < max_rounds:
        den = weights @ have.astype(np.float64)
        new = ~have & (den > 0)
        if not new.any():
            break
        num = weights @ (C * have[:, None])
        C[new] = num[new] / den[new, None]
        have |= new
        rounds += 1
        round_of[new] = rounds
    return C, have, round_of


def smooth_unknown(colours: np.ndarray, fixed: np.ndarray, weights: sp.csr_matrix, iterations: int) -> np.ndarray:
    """Jacobi smoothing of the colours (n, 3) of the vertices not fixed (n,) bool: each takes the
    weighted mean of its neighbours, iterations times (the fixed ones anchor it)."""
    C = colours.copy()
    den = np.asarray(weights.sum(1)).ravel()
    free = ~fixed & (den > 0)
    for _ in range(iterations):
        C[free] = (weights @ C)[free] / den[free, None]
    return C


# --------------------------------------------------------------------------------------------
# texel-space helpers (the texture wraps around in u)


def _dilate_wrap(mask: np.ndarray, radius: int) -> np.ndarray:
    """(h, w) bool mask dilated by a (2r+1) square, wrapping around in columns."""
    import cv2

    if radius <= 0 or not mask.any():
        return mask.copy()
    pad = np.concatenate([mask[:, -radius:], mask, mask[:, :radius]], 1).astype(np.uint8)
    out = cv2.dilate(pad, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
    return out[:, radius:-radius].astype(bool)


def _blur_wrap(img: np.ndarray, sigma: float) -> np.ndarray:
    """A Gaussian blur (sigma texels) of an (h, w[, c]) float32 image that wraps around in columns."""
    import cv2

    pad = int(np.ceil(3 * sigma)) + 1
    ext = np.concatenate([img[:, -pad:], img, img[:, :pad]], 1)
    out = cv2.GaussianBlur(ext, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    return out[:, pad:-pad]


def _distance_wrap(mask: np.ndarray) -> np.ndarray:
    """(h, w) float: each texel's distance (texels) to the nearest True texel of mask, wrapping in columns."""
    import cv2

    w = mask.shape[1]
    if not mask.any():
        return np.full(mask.shape, np.inf)
    pad = np.concatenate([mask[:, w // 2:], mask, mask[:, :w // 2]], 1)
    d = cv2.distanceTransform((~pad).astype(np.uint8), cv2.DIST_L2, 5)
    return d[:, w // 2: w // 2 + w].astype(np.float64)


def grid_laplacian_system(unknown: np.ndarray, known: np.ndarray,
                          screen: float = 0.0) -> tuple[sp.csr_matrix, sp.csr_matrix, np.ndarray]:
    """The 5-point Laplace system on a (h, w) texel grid that wraps in columns: unknown (h, w) bool
    texels are solved for, known (h, w) bool texels are Dirichlet values, the rest are absent
    (Neumann); screen >= 0 adds screen * x to the operator (a screened Poisson equation, whose
    solution decays away from the known texels). Returns (A (k, k) SPD, B (k, h*w) the Dirichlet
    coupling, idx (k,) flat indices of the unknowns) so that A x = B @ values gives x."""
    h, w = unknown.shape
    idx = np.flatnonzero(unknown.ravel())
    k = len(idx)
    pos = np.full(h * w, -1, np.int64)
    pos[idx] = np.arange(k)
    r, c = np.divmod(idx, w)
    rows_a, cols_a, rows_b, cols_b = [], [], [], []
    diag = np.zeros(k)
    for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        rr, cc = r + dr, np.mod(c + dc, w)
        inside = (rr >= 0) & (rr < h)
        j = np.where(inside, rr * w + cc, 0)
        nb_unknown = inside & unknown.ravel()[j]
        nb_known = inside & known.ravel()[j] & ~nb_unknown
        diag += nb_unknown | nb_known
        rows_a.append(np.flatnonzero(nb_unknown))
        cols_a.append(pos[j[nb_unknown]])
        rows_b.append(np.flatnonzero(nb_known))
        cols_b.append(j[nb_known])
    ra, ca = np.concatenate(rows_a), np.concatenate(cols_a)
    A = sp.csr_matrix((np.concatenate([-np.ones(len(ra)), diag + 1e-6 + screen]), (np.concatenate([ra, np.arange(k)]),
                       np.concatenate([ca, np.arange(k)]))), shape=(k, k))
    rb, cb = np.concatenate(rows_b), np.concatenate(cols_b)
    B = sp.csr_matrix((np.ones(len(rb)), (rb, cb)), shape=(k, h * w))
    return A, B, idx


def membrane(values: np.ndarray, known: np.ndarray, unknown: np.ndarray, coarse: int, band: int,
             decay: float = np.inf) -> np.ndarray:
    """(h, w, c) membrane interpolation into the unknown texels of the values (h, w, c) at the known
    texels (a Laplace equation, Dirichlet at the known texels, wrapping in columns; screened so
    that it fades over about decay texels from them): solved at 1/coarse resolution, then at full
    resolution in a band texels wide along the known texels with the coarse solution as the band's
    inner boundary. Returns values with the unknown texels filled."""
    from scipy.sparse.linalg import splu

    h, w, nc = values.shape
    out = np.where(known[..., None], values, 0.0)
    if not unknown.any():
        return out
    # the coarse grid must tile the columns exactly (they wrap): the largest factor <= coarse that
    # divides the width; rows are padded with absent texels instead
    coarse = max(k for k in range(1, max(int(coarse), 1) + 1) if w % k == 0)
    if coarse > 1 and h % coarse:
        pad = coarse - h % coarse
        grow = lambda a: np.concatenate([a, np.zeros((pad,) + a.shape[1:], a.dtype)], 0)  # noqa: E731
        return membrane(grow(values), grow(known), grow(unknown), coarse, band, decay)[:h]
    if coarse > 1 and h >= 4 * coarse:
        hc, wc = h // coarse, w // coarse
        kb = known.reshape(hc, coarse, wc, coarse)
        cnt = kb.sum((1, 3))
        vsum = (np.where(known[..., None], values, 0.0)).reshape(hc, coarse, wc, coarse, nc).sum((1, 3))
        kc = cnt > 0
        uc = unknown.reshape(hc, coarse, wc, coarse).any((1, 3)) & ~kc
        vc = np.where(kc[..., None], vsum / np.maximum(cnt, 1)[..., None], 0.0)
        A, B, idx = grid_laplacian_system(uc, kc, (coarse / decay) ** 2)
        xc = vc.reshape(-1, nc).copy()
        if len(idx):
            xc[idx] = splu(A.tocsc()).solve(B @ vc.reshape(-1, nc))
        xc = xc.reshape(hc, wc, nc).astype(np.float32)
        import cv2

        # bilinear up-sampling with the columns wrapped (pad one coarse column each side)
        padded = np.concatenate([xc[:, -1:], xc, xc[:, :1]], 1)
        up = cv2.resize(padded, ((wc + 2) * coarse, hc * coarse), interpolation=cv2.INTER_LINEAR).reshape(h, -1, nc)
        first = np.where(unknown[..., None], up[:, coarse:coarse + w].astype(np.float64), out)
        dist = _distance_wrap(known)
        fine = unknown & (dist <= band)
        inner = unknown & ~fine
        A, B, idx = grid_laplacian_system(fine, known | inner, 1.0 / decay ** 2)
        rhs_vals = np.where((known | inner)[..., None], np.where(known[..., None], values, first), 0.0)
        res = first.reshape(-1, nc).copy()
        if len(idx):
            # conjugate gradients from the coarse solution: the band is narrow, a few dozen steps do
            from scipy.sparse.linalg import cg

            rhs = B @ rhs_vals.reshape(-1, nc)
            M = sp.diags(1.0 / A.diagonal())
            for j in range(nc):
                res[idx, j], _ = cg(A, rhs[:, j], x0=res[idx, j], rtol=1e-4, maxiter=100, M=M)
        return np.where(unknown[..., None], res.reshape(h, w, nc), out)
    A, B, idx = grid_laplacian_system(unknown, known, 1.0 / decay ** 2)
    res = out.reshape(-1, nc).copy()
    res[idx] = splu(A.tocsc()).solve(B @ np.where(known[..., None], values, 0.0).reshape(-1, nc))
    return res.reshape(h, w, nc)


def random_phase_detail(patch: np.ndarray, shape: tuple[int, int], seed: int) -> np.ndarray:
    """(h, w, 3) periodic random-phase noise with the patch's (s, s, 3) power spectrum, averaged over
    directions (skin is about isotropic, and a scan's pixel grid puts peaks in a patch's spectrum
    that would tile the head with a hatch): one white-noise field shaped per channel, so the colours
    keep their correlation; each channel's variance is the patch's. Periodic, so it wraps across u."""
    h, w = shape
    s = patch.shape[0]
    win = np.outer(np.hanning(s + 2)[1:-1], np.hanning(s + 2)[1:-1])  # no leak from the patch's edges
    p = (patch - patch.mean((0, 1))) * win[..., None]
    power = np.abs(np.fft.fft2(p, axes=(0, 1))) ** 2  # (s, s, 3)
    fy, fx = np.meshgrid(np.fft.fftfreq(s), np.fft.fftfreq(s), indexing="ij")
    r = np.hypot(fx, fy).ravel()
    bins = np.linspace(0.0, np.sqrt(0.5), s // 2 + 2)
    which = np.clip(np.digitize(r, bins) - 1, 0, len(bins) - 2)
    count = np.maximum(np.bincount(which, minlength=len(bins) - 1), 1)
    centres = 0.5 * (bins[1:] + bins[:-1])
    gy, gx = np.meshgrid(np.fft.fftfreq(h), np.fft.rfftfreq(w), indexing="ij")
    gr = np.hypot(gx, gy)
    rng = np.random.default_rng(seed)
    N = np.fft.rfft2(rng.standard_normal((h, w)))
    out = np.zeros((h, w, 3))
    for c in range(3):
        radial = np.bincount(which, weights=power[..., c].ravel(), minlength=len(bins) - 1) / count
        radial[0] = 0.0  # no mean
        amp = np.sqrt(np.interp(gr, centres, radial, right=0.0))
        x = np.fft.irfft2(N * amp, s=(h, w))
        out[..., c] = x * np.sqrt(patch[..., c].var() / max(float(x.var()), 1e-18))
    return out


def detail_patch(texture: np.ndarray, seen: np.ndarray, allowed: np.ndarray, size: int,
                 sigma: float) -> tuple[np.ndarray | None, dict]:
    """The fine detail of a seen skin patch: (s, s, 3) texture minus its blur at sigma, from the
    square patch of side s <= size lying deepest inside seen & allowed texels (h, w) bool, or None
    when no patch of at least 8 texels fits. Returns (patch, report)."""
    import cv2

    ok = seen & allowed
    if not ok.any():
        return None, {"patch": None}
    d = _distance_wrap(~ok)  # distance to the nearest texel that is not usable
    r, c = np.unravel_index(int(np.argmax(d)), d.shape)
    half = int(min(size // 2, np.floor(d[r, c] / np.sqrt(2.0))))
    if half < 4:
        return None, {"patch": None}
    cols = np.mod(np.arange(c - half, c + half), texture.shape[1])
    rows = np.arange(r - half, r + half)
    if rows.min() < 0 or rows.max() >= texture.shape[0]:
        return None, {"patch": None}
    p = texture[rows][:, cols].astype(np.float32)
    # a band: finer than sigma, but not the texel-level aliasing of the scan's pixel grid (its
    # periodic pattern would tile the whole skull)
    hp = (cv2.GaussianBlur(p, (0, 0), 0.8, borderType=cv2.BORDER_REFLECT)
          - cv2.GaussianBlur(p, (0, 0), sigma, borderType=cv2.BORDER_REFLECT))
    return hp.astype(np.float64), {"patch": {"row": int(r), "col": int(c), "side": 2 * half,
                                             "detail_std": hp.std((0, 1)).round(4).tolist()}}


# --------------------------------------------------------------------------------------------
# the whole fill


@dataclass(frozen=True)
class CylindricalTexture:
    """A full-head cylindrical texture.

    image (height, width, 3) uint8 (row 0 is v = 1); face_uv (m, 3, 2) the texture coordinates
    (cylinder.py); seen (height, width) bool texels read from the scan; removed (height, width) bool
    texels whose scan colour was taken for cap or hair; covered (height, width) bool texels under
    a face; face_case (m,) int 1, 2, 3 the paper's cases (all, some, no corners bound); vertex_colours
    (n, 3) float in [0, 1] (bound, then propagated); binding: the vertex binding; report dict."""

    image: np.ndarray
    face_uv: np.ndarray
    seen: np.ndarray
    removed: np.ndarray
    covered: np.ndarray
    face_case: np.ndarray
    vertex_colours: np.ndarray
    binding: Binding | None
    report: dict = field(default_factory=dict)


def interpolate(bary: np.ndarray, values: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(k, d) the barycentric (k, 3) interpolation of values (n, d) at the corners (k, 3) int of each
    point's triangle: three gathers and weighted sums, the same numbers as an einsum over a
    gathered (k, 3, d) array at a third of its time."""
    out = bary[:, 0:1] * values[corners[:, 0]]
    out += bary[:, 1:2] * values[corners[:, 1]]
    out += bary[:, 2:3] * values[corners[:, 2]]
    return out


def fill_texture(vertices: np.ndarray, faces: np.ndarray, binding: Binding, lookup: ScanLookup | None, cfg,
                 head=None) -> CylindricalTexture:
    """The full-head cylindrical texture of a fitted head (vertices (n, 3) in the generic topology,
    in the scan's frame; faces (m, 3) the generic head's) from its binding and the scan (lookup).
    lookup None: no scan colours (every texel filled from the vertex colours, which then must be known)."""
    from ..generic import load_generic_head

    head = head or load_generic_head()
    t_all = time.perf_counter()
    times = {}
    t0 = time.perf_counter()
    layout = texture_layout(cfg, head)
    H, W = layout.height, layout.width
    times["layout"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    cov = layout.covered
    cov_idx, tf, tb = layout.cov_idx, layout.tface, layout.tbary
    corners = faces[tf]
    P = interpolate(tb, vertices, corners)  # texel points on the fitted surface
    nb = binding.bound[faces].sum(1)
    face_case = np.where(nb == 3, 1, np.where(nb > 0, 2, 3))
    times["texel_points"] = time.perf_counter() - t0

    # the scan's colours at the texels of faces with a bound corner (cases 1 and 2)
    t0 = time.perf_counter()
    K = len(tf)
    pix = np.zeros((K, 3))
    has_pix = np.zeros(K, bool)
    scalp_t = np.zeros(K, bool)
    removed_t = np.zeros(K, bool)
    skin_t = np.zeros(K, bool)
    if lookup is not None:
        # the eye sockets read the scanned eyeballs in front of them, bound or not
        sock = layout.socket[cov_idx]
        ask = np.flatnonzero((nb[tf] > 0) | sock)
        from ..mesh import vertex_normals

        N = interpolate(tb[ask], vertex_normals(vertices, faces), corners[ask])
        N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
        uv, dist = np.zeros((len(ask), 2)), np.full(len(ask), np.inf)
        reach = np.where(sock[ask], max(cfg.eye_lookup_mm, cfg.lookup_max_mm), cfg.lookup_max_mm)
        scan_n = [] if (cfg.delight and cfg.delight_normals == "scan") else None
        for eyes_part in (False, True):
            part = sock[ask] == eyes_part
            if part.any():
                uv[part], dist[part] = lookup.uv_at(P[ask[part]], N[part], float(reach[part][0]),
                                                    normals_out=None if eyes_part else scan_n)
        near = dist <= reach
        # the normals the shading is a function of, at the texels that read the scan
        tex_n = np.zeros((K, 3))
        tex_n[ask] = N
        if scan_n and scan_n[0] is not None:
            sn = tex_n[ask]
            sn[~sock[ask]] = scan_n[0]
            tex_n[ask] = sn
        ask, uv = ask[near], uv[near]
        pix[ask] = sample_image(lookup.image, uv)
        has_pix[ask] = True
        times["lookup"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        scalp_t = binding.zone.contains(P)
        test = np.flatnonzero(has_pix)
        skin_t[test] = binding.skin.is_skin(pix[test])
        removed_t = has_pix & scalp_t & ~skin_t
        # the mixed colours at a cap's or hair's edge: the scalp texels next to removed ones go too
        grid = np.zeros(H * W, bool)
        grid[cov_idx[removed_t]] = True
        grown = _dilate_wrap(grid.reshape(H, W), cfg.cap_margin_texels).ravel()[cov]
        removed_t |= grown & scalp_t & has_pix
        # specks and threads of skin colour among the hair: what an opening of the seen scalp removes
        if cfg.scalp_opening_texels > 0:
            grid[:] = False
            grid[cov_idx[has_pix & scalp_t & ~removed_t]] = True
            r = cfg.scalp_opening_texels
            opened = ~_dilate_wrap(~grid.reshape(H, W), r)
            opened = _dilate_wrap(opened, r).ravel()[cov]
            removed_t |= has_pix & scalp_t & ~opened
        has_pix &= ~removed_t
        # the outermost seen texels read the scan at its rim, where the image's pixels mix with the
        # unscanned ones (black): they are filled and blended instead
        if cfg.seen_erosion_texels > 0:
            grid[:] = False
            grid[cov_idx[~has_pix]] = True
            grid |= ~cov
            rim = _dilate_wrap(grid.reshape(H, W), cfg.seen_erosion_texels).ravel()[cov]
            has_pix &= ~rim
        times["cap_hair"] = time.perf_counter() - t0

    # the fill's seeds: bound vertices of skin colour (a dark hair's shadow at the hairline, a brow,
    # are bound, but the skull they would tint is skin); tested on the scan's colours, as the texels
    known = binding.bound & binding.skin.is_skin(binding.colours)
    if known.sum() < 3:
        known = binding.bound.copy()

    # shading removal: the lighting fitted on the seen skin texels' colours and normals, divided out
    # of the seen texels and of the bound vertices' colours (the fill's seeds), so both are albedo
    light_rep = {"done": False}
    vertex_cols = binding.colours
    t0 = time.perf_counter()
    if lookup is not None and cfg.delight and has_pix.any():
        from ..mesh import vertex_normals as _vn
        from .delight import fit_shading

        R = head.head_frame(vertices)[:3, :3]  # rows: the head frame's axes in the scan's frame
        do = np.flatnonzero(has_pix & ~layout.socket[cov_idx])  # the sockets show eyeballs, not this surface
        fit_t = (skin_t & ~_eyes_mouth(head, faces)[tf])[do]  # of do: the skin that fits the light
        light_rep = {"done": False, "reason": "fewer than 100 seen skin texels"}
        if fit_t.sum() >= 100:
            from .delight import cylindrical_scanner_axis, radial_view_cos

            n_do = tex_n[do]
            # a cylindrical range scan's lamp turns with the scanner: its light runs along each
            # column's ray, so the shading depends on the normal against that ray, not on it alone
            axis = (cylindrical_scanner_axis(lookup.mesh.vertices, lookup.mesh.uv)
                    if cfg.delight_view == "auto" and lookup.corner_uv is None else None)
            view_t = None if axis is None else radial_view_cos(P[do], n_do, axis)
            n_do = n_do @ R.T
            shade = fit_shading(pix[do[fit_t]], n_do[fit_t], cfg.delight_order, cfg.delight_channels,
                                cfg.delight_tone, cfg.delight_iterations, cfg.delight_ridge, cfg.delight_floor,
                                cfg.delight_max_samples, None if view_t is None else view_t[fit_t])
            s_t = shade.at(n_do, view_t)
            pix[do] = np.clip(pix[do] / s_t, 0.0, 1.0)
            vertex_cols = binding.colours.copy()
            vb = binding.scan_bound
            vn = _vn(vertices, faces)[vb]
            vertex_cols[vb] = shade.remove(binding.colours[vb], vn @ R.T,
                                           None if axis is None else radial_view_cos(vertices[vb], vn, axis))
            lum = s_t[::max(1, len(s_t) // 20000), 0] if shade.coefficients.shape[1] == 1 else s_t[::max(1, len(s_t) // 20000)].mean(1)
            light_rep = {"done": True, "normals": cfg.delight_normals, "fitted_texels": int(fit_t.sum()),
                         **shade.report, "seen_shading_p1_p99": np.percentile(lum, (1, 99)).round(4).tolist()}
    times["delight"] = time.perf_counter() - t0

    # vertex colours: bound from the image, the rest by the rounds of Eq. 14, then smoothed
    t0 = time.perf_counter()
    weights = edge_weights(head.vertices, faces)
    if not known.any():
        raise FacefitError("no vertex of the fit is bound to the scan's colours: the texture has nothing to start "
                           "from; check the fit (report.json: bound) and the scan's texture")
    C, have, round_of = propagate_colours(vertex_cols, known, weights)
    rounds = int(round_of.max())
    # far from what the scan saw, the colour tends to the subject's own skin tone (the median of the
    # skin-coloured bound vertices): the rounds alone carry a shadowed hairline's or nape's colour
    # over the whole skull
    tone = np.median(vertex_cols[known], axis=0)
    w = np.clip(np.where(have, round_of, rounds) / max(cfg.tone_rounds, 1e-9), 0.0, 1.0)[:, None]
    C = np.where(known[:, None], C, (1.0 - w) * C + w * tone)
    C = smooth_unknown(C, known, weights, cfg.smooth_unseen_iterations)
    times["propagation"] = time.perf_counter() - t0

    # Eq. 15 everywhere (the seen texels then take their pixel)
    t0 = time.perf_counter()
    base = interpolate(tb, C, corners).astype(np.float32)
    img = np.zeros((H * W, 3), np.float32)
    img[cov_idx] = np.where(has_pix[:, None], pix, base)
    seen = np.zeros(H * W, bool)
    seen[cov_idx[has_pix]] = True
    seen = seen.reshape(H, W)
    covered = cov.reshape(H, W)
    guide = np.zeros((H * W, 3), np.float32)
    guide[cov_idx] = base
    guide = guide.reshape(H, W, 3)
    img = img.reshape(H, W, 3)
    rep = {}
    if cfg.detail and seen.any():
        allowed = np.zeros(H * W, bool)
        allowed[cov_idx[~scalp_t & skin_t]] = True
        allowed = (allowed & ~layout.feature).reshape(H, W)
        patch, rep = detail_patch(img, seen, allowed, cfg.detail_patch_texels, cfg.detail_sigma_texels)
        if patch is not None:
            patch = patch * min(1.0, cfg.detail_max_std / max(float(patch.std((0, 1)).max()), 1e-12))
            guide += (cfg.detail_gain * random_phase_detail(patch, (H, W), cfg.detail_seed)).astype(np.float32)
    times["detail"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    unseen = covered & ~seen
    if cfg.blend and seen.any() and unseen.any():
        diff = np.where(seen[..., None], img - guide, 0.0)
        if cfg.blend_feather_texels > 0:
            # the seen texels nearest the border cross-fade into the synthesised texture (with the seen
            # colours' local mean): two independent fine textures meeting at a line always step more
            # than either varies within itself
            m = seen.astype(np.float32)
            sig = float(cfg.blend_feather_texels)
            low = _blur_wrap(diff.astype(np.float32), sig) / np.maximum(_blur_wrap(m, sig), 1e-6)[..., None]
            alpha = np.clip((_distance_wrap(unseen) - 0.5) / sig, 0.0, 1.0)[..., None]
            diff = np.where(seen[..., None], alpha * diff + (1.0 - alpha) * low, 0.0)
            img[seen] = guide[seen] + diff[seen]
        corr = membrane(diff, seen, unseen, cfg.blend_coarse, cfg.blend_band_texels, cfg.blend_decay_texels)
        img[unseen] = guide[unseen] + corr[unseen]
    else:
        img[unseen] = guide[unseen]
    times["blend"] = time.perf_counter() - t0

    # texels under no face take the nearest covered texel's colour (bleeding room for mip-maps)
    t0 = time.perf_counter()
    img = img.reshape(-1, 3)[layout.nearest].reshape(H, W, 3)
    image = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    times["finish"] = time.perf_counter() - t0
    removed = np.zeros(H * W, bool)
    removed[cov_idx[removed_t]] = True
    times["total"] = time.perf_counter() - t_all
    report = {
        "width": W, "height": H, "covered_texels": int(cov.sum()), "seen_texels": int(seen.sum()),
        "removed_texels": int(removed.sum()), "filled_texels": int(unseen.sum()),
        "faces_by_case": {str(k): int((face_case == k).sum()) for k in (1, 2, 3)},
        "propagation_rounds": rounds, "detail": rep.get("patch"), "lighting": light_rep, "binding": binding.report,
        "seconds": {k: round(v, 4) for k, v in times.items()},
    }
    return CylindricalTexture(image, layout.face_uv, seen, removed.reshape(H, W), covered, face_case, C, binding, report)
