"""Vertex-to-image binding with cap and hair removal (paper section 6.2).

A vertex is bound when the fit bound it to the scan (it took the scan's texture coordinates there).
Cap and hair removal unbinds the vertices whose colour lies more than eta standard deviations off
the forehead's: the paper's test, made in log RGB (shading scales a colour, so it shifts all three
logs alike) with the forehead's covariance, a floor on it, and extra spread along the grey axis for
shading. It acts only on the scalp (above the brows, or behind the tragions): stubble, brows and
lips are skin the scan saw and stay bound; hair over the skull and the cap go.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import FacefitError
from ..mesh import vertex_adjacency


def sample_image(image: np.ndarray, uv: np.ndarray, blur_px: float = 0.0) -> np.ndarray:
    """(k, 3) float RGB in [0, 1]: bilinear samples of image (h, w, 3) uint8 at uv (k, 2) (v up; the
    pixel centres at (i + 0.5) / w, (j + 0.5) / h). blur_px > 0: the mean of five samples, at uv and
    blur_px pixels either side along u and v (a cheap blur that costs nothing on a large photograph).

    The toolkit's one image sampler, with one edge rule: u wraps around (a cylindrical texture and a
    cylindrical scan's image are periodic in u; elsewhere the last column simply meets the first),
    v clamps to the first and last rows (the top and bottom of an image never meet). OpenCV's remap
    on the uint8 image: no float copy of a large photograph; its weights are exact to 1/32 pixel and
    its samples rounded to whole levels (within 0.5/255 of exact bilinear)."""
    import cv2

    img = np.ascontiguousarray(image[..., :3])
    h, w = img.shape[:2]
    uv = np.asarray(uv, np.float64)
    n = len(uv)
    x0 = np.mod(uv[:, 0], 1.0) * w - 0.5
    y0 = (1.0 - uv[:, 1]) * h - 0.5
    offsets = [(0.0, 0.0)] if blur_px <= 0 else [(0.0, 0.0), (blur_px, 0.0), (-blur_px, 0.0), (0.0, blur_px), (0.0, -blur_px)]
    cols = 1024  # cv2.remap maps must stay below 32767 on each side
    rows = max(1, -(-n // cols))
    out = np.zeros((n, 3))
    for dx, dy in offsets:
        x = np.zeros(rows * cols, np.float32)
        y = np.zeros(rows * cols, np.float32)
        # x past either edge wraps (BORDER_WRAP); y is clamped here, so the wrap never reaches it
        x[:n], y[:n] = x0 + dx, np.clip(y0 + dy, 0.0, h - 1)
        s = cv2.remap(img, x.reshape(rows, cols), y.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        out += s.reshape(-1, 3)[:n]
    return out / (255.0 * len(offsets))


def log_colour(colours: np.ndarray) -> np.ndarray:
    """(k, 3) log RGB of colours (k, 3) in [0, 1] (offset so that black stays finite)."""
    return np.log(np.asarray(colours, np.float64) + 0.02)


@dataclass(frozen=True)
class SkinModel:
    """The forehead's colour statistics: mean (3,) and covariance (3, 3) in log RGB, with the floor
    and the shading spread in; eta the threshold in standard deviations."""

    mean: np.ndarray
    cov: np.ndarray
    eta: float
    samples: int

    def distance(self, colours: np.ndarray) -> np.ndarray:
        """(k,) Mahalanobis distance of colours (k, 3) in [0, 1] to the forehead's, in standard deviations."""
        d = log_colour(colours) - self.mean
        return np.sqrt(((d @ np.linalg.inv(self.cov)) * d).sum(1))

    def is_skin(self, colours: np.ndarray) -> np.ndarray:
        return self.distance(colours) <= self.eta

    def report(self) -> dict:
        return {"mean_rgb": np.exp(self.mean).round(4).tolist(), "std_log": np.sqrt(np.diag(self.cov)).round(4).tolist(),
                "eta": self.eta, "samples": self.samples}


def skin_model(colours: np.ndarray, cfg) -> SkinModel:
    """The forehead colour model from forehead colours (k, 3) in [0, 1], k >= 3: mean and covariance
    of the log colours after one round dropping those beyond 3 standard deviations (a cap edge or
    a stray hair in the sample), then the floor (sigma_floor) and the grey-axis shading spread."""
    x = log_colour(colours)
    if len(x) < 3:
        raise FacefitError(f"only {len(x)} forehead vertices are bound to the scan: cap and hair removal needs the "
                           "forehead; check the fit (report.json) or give landmarks")
    # robust first: a few samples on a cap's edge, a stray hair or a photograph's border would
    # inflate the spread so much that no test could drop them
    med = np.median(x, 0)
    mad = 1.4826 * np.median(np.abs(x - med), 0) + 1e-3
    keep = (np.abs(x - med) <= 3.0 * mad).all(1)
    if keep.sum() < 3:
        keep[:] = True
    mu, cov = x[keep].mean(0), np.cov(x[keep].T) + 1e-8 * np.eye(3)
    grey = np.full(3, 1.0 / np.sqrt(3.0))
    cov = cov + cfg.sigma_floor ** 2 * np.eye(3) + cfg.shading_sigma ** 2 * np.outer(grey, grey)
    return SkinModel(mu, cov, float(cfg.eta), int(keep.sum()))


def head_frame_points(head, fit_vertices: np.ndarray, points: np.ndarray) -> np.ndarray:
    """points (k, 3) in the fit's frame, in the fit's own head frame (x left, y up, z forward, mm)."""
    T = head.head_frame(fit_vertices)
    return np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]


@dataclass(frozen=True)
class ScalpZone:
    """Where cap and hair removal acts, in the fit's head frame (mm): above brow_top_y, behind
    behind_z, or the temples (beyond temple_x sideways and above temple_y)."""

    frame: np.ndarray      # (4, 4) fit frame -> head frame
    brow_top_y: float
    behind_z: float
    temple_x: float
    temple_y: float
    neck_y: float

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(k,) bool for points (k, 3) in the fit's frame."""
        p = np.asarray(points, np.float64) @ self.frame[:3, :3].T + self.frame[:3, 3]
        return ((p[:, 1] > self.brow_top_y) | (p[:, 2] < self.behind_z) | (p[:, 1] < self.neck_y)
                | ((np.abs(p[:, 0]) > self.temple_x) & (p[:, 1] > self.temple_y)))


def scalp_zone(head, fit_vertices: np.ndarray, cfg) -> ScalpZone:
    """The scalp zone of a fit (fit_vertices (n, 3) in the generic topology): above the brows' top by
    scalp_above_brows_mm, behind the tragions by scalp_behind_tragion_mm, or the temples: further
    sideways than the eyes' outer corners by scalp_lateral_of_eyes_mm and above the tragions (head
    frame; a cap's edge and the hairline come down there); and the neck below the chin (gnathion) by
    neck_below_chin_mm (a collar)."""
    T = head.head_frame(fit_vertices)
    P = fit_vertices @ T[:3, :3].T + T[:3, 3]
    fp = head.points("feature_points")
    brows = [i for n, i in fp.items() if n.startswith("brow")]
    lm = head.points("landmarks")
    top = float(P[brows, 1].max()) + cfg.scalp_above_brows_mm
    behind = float(min(P[lm["t_l"], 2], P[lm["t_r"], 2])) - cfg.scalp_behind_tragion_mm
    ex = P[[lm["ex_l"], lm["ex_r"]]]
    tragion_y = float(max(P[lm["t_l"], 1], P[lm["t_r"], 1]))
    neck = float(P[lm["gn"], 1]) - cfg.neck_below_chin_mm
    return ScalpZone(T, top, behind, float(np.abs(ex[:, 0]).max()) + cfg.scalp_lateral_of_eyes_mm, tragion_y, neck)


def forehead_vertices(head, fit_vertices: np.ndarray, cfg) -> np.ndarray:
    """(n,) bool: the forehead sample, forehead_low_mm .. forehead_high_mm above the glabella and
    within forehead_half_width_mm of it sideways, in front of the glabella's depth less 40 mm."""
    P = head_frame_points(head, fit_vertices, fit_vertices)
    g = P[head.points("landmarks")["g"]]
    dy = P[:, 1] - g[1]
    return ((dy >= cfg.forehead_low_mm) & (dy <= cfg.forehead_high_mm) & (np.abs(P[:, 0] - g[0]) <= cfg.forehead_half_width_mm)
            & (P[:, 2] > g[2] - 40.0))


def feature_vertices(head) -> np.ndarray:
    """(n,) bool: the generic head's vertices in its eyes, nose and mouth regions (those annotated)."""
    feature = np.zeros(head.n_vertices, bool)
    for name in ("eyes", "nose", "mouth"):
        try:
            feature[head.region(name)] = True
        except FacefitError:
            pass
    return feature


@dataclass(frozen=True)
class Binding:
    """The vertex binding of a fit to its scan's colour image.

    scan_bound (n,) bool: bound by the fit (finite scan uv); removed (n,) bool: unbound by cap/hair
    removal; bound (n,) = scan_bound & ~removed; colours (n, 3) float in [0, 1] of the scan_bound
    vertices (0 elsewhere); scalp (n,) bool: in the scalp zone; skin: the forehead colour model."""

    scan_bound: np.ndarray
    removed: np.ndarray
    bound: np.ndarray
    colours: np.ndarray
    scalp: np.ndarray
    skin: SkinModel
    zone: ScalpZone
    report: dict = field(default_factory=dict)


def bind_to_image(fit_vertices: np.ndarray, faces: np.ndarray, fit_uv: np.ndarray, fit_bound: np.ndarray,
                  image: np.ndarray, cfg, head=None) -> Binding:
    """Bind a fit's vertices (fit_vertices (n, 3), faces (m, 3), fit_uv (n, 2) scan uv, NaN where
    unbound, fit_bound (n,) bool) to the scan's colour image (h, w, 3) uint8, removing cap and hair
    (module docstring). cfg: TextureConfig."""
    from ..generic import load_generic_head

    head = head or load_generic_head()
    uv = np.asarray(fit_uv, np.float64)
    scan_bound = np.asarray(fit_bound, bool) & np.isfinite(uv).all(1)
    colours = np.zeros((len(uv), 3))
    colours[scan_bound] = sample_image(image, uv[scan_bound], cfg.vertex_blur_px)
    zone = scalp_zone(head, fit_vertices, cfg)
    scalp = zone.contains(fit_vertices)
    fore = forehead_vertices(head, fit_vertices, cfg) & scan_bound
    sample = "forehead"
    if fore.sum() < cfg.forehead_min_vertices:
        # a scan cut off above the brows (or a fringe over the forehead): the cheeks and chin, the
        # face's skin outside the eyes, nose and mouth, stand in for the forehead
        cheeks = scan_bound & ~scalp & ~feature_vertices(head)
        if cheeks.sum() > fore.sum():
            fore, sample = cheeks, "cheeks (the forehead is not bound)"
    skin = skin_model(colours[fore], cfg)
    removed = np.zeros(len(uv), bool)
    test = scan_bound & scalp
    removed[test] = ~skin.is_skin(colours[test])
    # specks of cap or hair that pass the colour test: scalp vertices left bound among unbound ones
    A = vertex_adjacency(len(uv), faces)
    deg = np.maximum(np.asarray(A.sum(1)).ravel(), 1)
    for _ in range(cfg.cap_island_rounds):
        bound_now = (scan_bound & ~removed).astype(np.float64)
        share = (A @ bound_now) / deg
        speck = scan_bound & ~removed & scalp & (share < 0.5)
        if not speck.any():
            break
        removed |= speck
    bound = scan_bound & ~removed
    report = {"scan_bound": int(scan_bound.sum()), "removed_cap_hair": int(removed.sum()), "bound": int(bound.sum()),
              "scalp_vertices": int(scalp.sum()), "forehead": {**skin.report(), "sample": sample}}
    return Binding(scan_bound, removed, bound, colours, scalp, skin, zone, report)
