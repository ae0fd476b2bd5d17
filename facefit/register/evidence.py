"""Feature points from the scan's own evidence (beyond the paper's prior-free warp, and beyond the shape
prior): the eye corners and the mouth's corners and lip midpoints found in a frontal colour image of
the textured scan, each with a confidence and checked against the prior fit's point.

A shape prior spanned by MakeHuman's targets puts the features where a MakeHuman face has them: on
faces outside its span the eye corners and the lips come out biased by 2-4 mm, while the scan's texture
shows them crisply (the sclera and iris against the lids, the vermilion against the skin). The scan
is ray cast orthographically along the head frame's forward axis (from the prior fit's pose), so every
pixel carries the 3D point it shows; a feature found in the image is that pixel's point.

Frames: "head frame" is the generic head's (x the subject's left, y up, z forward) under the fit's
similarity; every function takes geometry already mapped into it. Image columns run along +x (the
subject's left on the image's right, as a viewer sees the face), rows along -y.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import EvidenceConfig


@dataclass(frozen=True)
class FrontalImage:
    """An orthographic frontal view. rgb (h, w, 3) float in [0, 1]; points (h, w, 3) head-frame hit
    points (NaN where no surface); valid (h, w) bool (a hit on a triangle whose texture is continuous);
    x0, y0 the head-frame x, y of pixel (0, 0)'s centre; pixel_mm its size."""

    rgb: np.ndarray
    points: np.ndarray
    valid: np.ndarray
    x0: float
    y0: float
    pixel_mm: float

    def pixel(self, xy: np.ndarray) -> np.ndarray:
        """(k, 2) float (row, col) of head-frame points xy (k, 2) or (k, 3)."""
        xy = np.atleast_2d(np.asarray(xy, np.float64))[:, :2]
        return np.stack([(self.y0 - xy[:, 1]) / self.pixel_mm, (xy[:, 0] - self.x0) / self.pixel_mm], 1)

    def xy(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(k, 2) head-frame x, y of pixel centres."""
        return np.stack([self.x0 + np.asarray(cols) * self.pixel_mm, self.y0 - np.asarray(rows) * self.pixel_mm], 1)


@dataclass(frozen=True)
class Detection:
    """A feature point found on the scan. point (3,) head frame (None when nothing was found);
    confidence in [0, 1]; offset_mm its distance from the prior's point; accepted: it passed the
    checks against the prior; source "colour" or "geometry"; why: what decided."""

    name: str
    point: np.ndarray | None
    confidence: float
    offset_mm: float
    accepted: bool
    source: str
    why: str


def frontal_image(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, texture: np.ndarray,
                  center: np.ndarray, half_width_mm: float, half_height_mm: float, pixel_mm: float,
                  max_uv_span: float = 0.05, min_z: float = -np.inf, scene=None,
                  scan_from_head: np.ndarray | None = None) -> FrontalImage:
    """Ray cast the textured mesh (vertices (n, 3) head frame, faces (m, 3), per-vertex uv (n, 2) in
    [0, 1] with v up, texture (th, tw, 3) uint8) along -z over a window of 2 half_width_mm x 2
    half_height_mm around center (3,) at pixel_mm. A triangle whose corners' uv span more than
    max_uv_span straddles a texture seam (per-vertex uv cannot say which side): its pixels are
    invalid, as are hits behind min_z (through a hole in the face onto the back of the head).
    scene: an Open3D RaycastingScene of the same mesh in the scan frame, with scan_from_head (4, 4)
    the similarity head -> scan (the fit's ScanSurface has one: no second scene is built)."""
    import open3d as o3d

    cols = int(round(2 * half_width_mm / pixel_mm))
    rows = int(round(2 * half_height_mm / pixel_mm))
    x0, y0 = float(center[0]) - half_width_mm + pixel_mm / 2, float(center[1]) + half_height_mm - pixel_mm / 2
    X, Y = np.meshgrid(x0 + np.arange(cols) * pixel_mm, y0 - np.arange(rows) * pixel_mm)
    z = float(center[2]) + 60.0  # in front of any face around center
    rays = np.zeros((rows * cols, 6), np.float64)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = X.ravel(), Y.ravel(), z, -1.0
    scale = 1.0
    if scene is None:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32))
    else:
        A = np.asarray(scan_from_head, np.float64)
        scale = float(np.cbrt(np.linalg.det(A[:3, :3])))
        rays[:, :3] = rays[:, :3] @ A[:3, :3].T + A[:3, 3]
        rays[:, 3:] = rays[:, 3:] @ (A[:3, :3] / scale).T
    hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
    hit = {"t_hit": o3d.core.Tensor(hit["t_hit"].numpy() / scale), "primitive_ids": hit["primitive_ids"],
           "primitive_uvs": hit["primitive_uvs"]}
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t) & (z - t >= min_z)
    tri = hit["primitive_ids"].numpy()[ok].astype(np.int64)
    bc = hit["primitive_uvs"].numpy()[ok].astype(np.float64)
    f = faces[tri]
    w = np.stack([1.0 - bc.sum(1), bc[:, 0], bc[:, 1]], 1)
    pts = np.full((rows * cols, 3), np.nan)
    pts[ok] = (vertices[f] * w[..., None]).sum(1)
    rgb = np.zeros((rows * cols, 3))
    valid = ok.copy()
    if uv is not None and texture is not None:
        tuv = uv[f]
        span = tuv.max(1) - tuv.min(1)
        seam = (span > max_uv_span).any(1)
        q = (tuv * w[..., None]).sum(1)
        th, tw = texture.shape[:2]
        c = np.clip(np.round(q[:, 0] * (tw - 1)).astype(np.int64), 0, tw - 1)
        r = np.clip(np.round((1.0 - q[:, 1]) * (th - 1)).astype(np.int64), 0, th - 1)
        rgb[ok] = texture[r, c, :3] / 255.0
        valid[np.nonzero(ok)[0][seam]] = False
    else:
        valid[:] = False
    rgb, valid = rgb.reshape(rows, cols, 3), valid.reshape(rows, cols)
    ok2 = ok.reshape(rows, cols)
    gap = ok2 & ~valid
    if gap.any() and valid.any():
        # a seam's pixels take the colour around them (a thin line: cv2.inpaint), so that a seam through
        # the lips does not cut them in two; their points stay, they are surface
        import cv2

        img8 = np.clip(rgb * 255.0, 0, 255).astype(np.uint8)
        rgb = cv2.inpaint(img8, gap.astype(np.uint8), 3, cv2.INPAINT_TELEA).astype(np.float64) / 255.0
        valid = ok2
    return FrontalImage(rgb, pts.reshape(rows, cols, 3), valid, x0, y0, pixel_mm)


def prepare_lab() -> None:
    """Make OpenCV build its float RGB -> Lab tables (35-50 ms, on the first conversion of a process);
    fit_scan has a thread do it while the fit works towards the colour evidence (OpenCV runs
    outside the GIL)."""
    import cv2

    cv2.cvtColor(np.zeros((1, 1, 3), np.float32), cv2.COLOR_RGB2LAB)


def lab(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) CIE Lab (L 0-100) of rgb (..., 3) float in [0, 1]."""
    import cv2

    shape = rgb.shape
    # one row of pixels: OpenCV converts row by row, and a column of 1-pixel rows is 10x slower
    return cv2.cvtColor(np.ascontiguousarray(rgb.reshape(1, -1, 3), np.float32), cv2.COLOR_RGB2LAB).reshape(shape)


def otsu_threshold(values: np.ndarray, bins: int = 64) -> tuple[float, float]:
    """(threshold, separation in [0, 1]) of values (k,): Otsu's split, and its between-class share of
    the variance (near 1: two well-separated populations, near 0: one)."""
    v = np.asarray(values, np.float64)
    if len(v) < 4 or np.ptp(v) <= 0:
        return float(v.mean()) if len(v) else 0.0, 0.0
    hist, edges = np.histogram(v, bins)
    p = hist / hist.sum()
    centres = (edges[:-1] + edges[1:]) / 2
    w0 = np.cumsum(p)
    m0 = np.cumsum(p * centres)
    mt = m0[-1]
    between = (mt * w0 - m0) ** 2 / np.maximum(w0 * (1 - w0), 1e-12)
    k = int(np.argmax(between[:-1]))
    return float(edges[k + 1]), float(between[k] / max(v.var(), 1e-12))


def _component_near(mask: np.ndarray, seed_rc: np.ndarray, max_px: float) -> np.ndarray | None:
    """The connected component of mask (h, w) bool nearest seed_rc (2,) (within max_px), or None."""
    import cv2

    n, lab_img = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return None
    rr, cc = np.nonzero(mask)
    d = np.hypot(rr - seed_rc[0], cc - seed_rc[1])
    ids = lab_img[rr, cc]
    best = np.full(n, np.inf)
    np.minimum.at(best, ids, d)
    best[0] = np.inf
    sizes = np.bincount(ids, minlength=n)
    # the nearest component, ties to the larger; tiny specks (under 1 % of the mask) do not count
    ok = sizes >= max(4, 0.01 * mask.sum())
    best[~ok] = np.inf
    k = int(np.argmin(best))
    return None if not np.isfinite(best[k]) or best[k] > max_px else lab_img == k


def _point_at(img: FrontalImage, rc: tuple[int, int], radius: int = 2) -> np.ndarray | None:
    """The head-frame point shown at pixel rc, or the mean of valid ones within radius pixels."""
    r, c = rc
    P = img.points[max(r - radius, 0): r + radius + 1, max(c - radius, 0): c + radius + 1].reshape(-1, 3)
    P = P[np.isfinite(P).all(1)]
    if not len(P):
        return None
    p = img.points[r, c]
    return p.copy() if np.isfinite(p).all() else P.mean(0)


def _point_at_xy(img: FrontalImage, xy: np.ndarray, rc: tuple[int, int], radius: int = 2) -> np.ndarray | None:
    """The head-frame point at xy (2,) (a sub-pixel position; rc its pixel): x, y themselves and the depth
    of the surface the pixel shows (a pixel's centre is up to half a pixel, 0.125 mm, from xy: rounding
    to it moved one side's corners outward and the other's inward). Without surface at rc: the mean
    of the valid points within radius pixels, as _point_at."""
    h, w = img.valid.shape
    r, c = rc
    if not (0 <= r < h and 0 <= c < w):
        return None
    p = img.points[r, c]
    if not np.isfinite(p).all():
        return _point_at(img, rc, radius)
    return np.array([xy[0], xy[1], p[2]])


def _window(img: FrontalImage, lo_xy: np.ndarray, hi_xy: np.ndarray) -> tuple[slice, slice]:
    """Row and column slices of the pixels between head-frame corners lo_xy (x, y min) and hi_xy."""
    (r0, c0), (r1, c1) = img.pixel(np.array([[lo_xy[0], hi_xy[1]], [hi_xy[0], lo_xy[1]]]))
    h, w = img.valid.shape
    return (slice(int(np.clip(np.floor(r0), 0, h)), int(np.clip(np.ceil(r1) + 1, 0, h))),
            slice(int(np.clip(np.floor(c0), 0, w)), int(np.clip(np.ceil(c1) + 1, 0, w))))


def _on_edge(r: int, c: int, shape: tuple, margin: int = 1) -> bool:
    """Whether pixel (r, c) lies within margin pixels of the border of a window of shape (h, w): a
    feature's extreme there is the window's, not the feature's."""
    return r < margin or c < margin or r >= shape[0] - margin or c >= shape[1] - margin


def _smooth(score: np.ndarray, valid: np.ndarray, sigma_px: float) -> np.ndarray:
    """score (h, w) blurred by a Gaussian of sigma_px over the valid (h, w) pixels only (skin pores,
    lashes and stubble are finer than the features)."""
    if sigma_px <= 0:
        return score
    from scipy.ndimage import gaussian_filter

    w = gaussian_filter(valid.astype(np.float64), sigma_px)
    return gaussian_filter(np.where(valid, score, 0.0), sigma_px) / np.maximum(w, 1e-9)


def close_mask(mask: np.ndarray, size_px: float) -> np.ndarray:
    """(h, w) bool: mask (h, w) bool morphologically closed by a square of about size_px pixels, made odd
    (centred). OpenCV anchors an even kernel off its centre and a closing with it moves the mask by
    one pixel right and down (+x and -y here): with 4 px the eye corners all came out 0.25 mm to the
    subject's left and low, en_l 0.8 mm lateral against en_r's 0.4."""
    import cv2

    k = 2 * (max(1, int(round(size_px))) // 2) + 1
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((k, k), np.uint8)).astype(bool)


def mask_end(t: np.ndarray, s: np.ndarray, pixel_mm: float, depth_mm: float) -> tuple[float, float]:
    """(t, s) mm of the end of a pixel mask along an axis: the mask's edge beyond its extreme pixels
    (their centres lie half a pixel inside it) at the middle of the pixels within depth_mm of the
    extreme. t (k,) float: the mask pixels' centres along the axis (the end at the largest t), s (k,)
    across. A mask's end is a short edge (the lips' colour ends bluntly at the commissure over 1-3 mm
    of rows): its first pixel in scan order (numpy's argmax) is that edge's top, 0.3-0.5 mm above the
    corner the edge's middle is."""
    t, s = np.asarray(t, np.float64), np.asarray(s, np.float64)
    end = t >= t.max() - max(depth_mm, 1e-9)
    return float(t.max() + pixel_mm / 2), float((s[end].min() + s[end].max()) / 2)


def _reject(names, why: str, source: str = "colour") -> list[Detection]:
    return [Detection(n, None, 0.0, float("nan"), False, source, why) for n in names]


def _checked(name: str, point: np.ndarray | None, prior: np.ndarray, confidence: float, max_offset_mm: float,
             min_confidence: float, why: str, residual_mm: float | None = None,
             max_residual_mm: float | None = None) -> Detection:
    """A Detection of point against the prior's point (3,): accepted when found, within max_offset_mm
    and at least min_confidence; the confidence falls linearly with the offset. residual_mm (a corner
    of a symmetric pair: the lesser of its pair_residuals and its image-plane offset): what neither the
    prior's point nor a change of the pair's width explains; it takes the offset's place in the
    confidence and in the check (refused over max_residual_mm; its depth, the scan's surface, within
    max_offset_mm of the prior's), so that a face wider than the prior's is not refused for being
    wider twice, once by the width factor in confidence and again by its corners' distance."""
    if point is None:
        return Detection(name, None, 0.0, float("nan"), False, "colour", "no surface at the found pixel")
    off = float(np.linalg.norm(point - prior))
    judged = off if residual_mm is None else float(residual_mm)
    conf = float(np.clip(confidence * (1.0 - 0.5 * judged / max_offset_mm), 0.0, 1.0))
    if residual_mm is None and off > max_offset_mm:
        return Detection(name, point, conf, off, False, "colour", f"{off:.1f} mm from the prior's point (over {max_offset_mm})")
    depth = float(abs(point[2] - prior[2]))
    if residual_mm is not None and depth > max_offset_mm:
        return Detection(name, point, conf, off, False, "colour", f"{depth:.1f} mm in depth from the prior's point (over {max_offset_mm})")
    if residual_mm is not None and judged > max_residual_mm:
        return Detection(name, point, conf, off, False, "colour",
                         f"{judged:.1f} mm off the prior's point, and off it moved by the pair's width change (over "
                         f"{max_residual_mm}): neither the prior's corner nor a symmetric change of the feature's width")
    if conf < min_confidence:
        return Detection(name, point, conf, off, False, "colour", f"weak evidence ({why}, confidence {conf:.2f})")
    return Detection(name, point, conf, off, True, "colour", why)


def pair_residuals(points: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """What a symmetric change of a pair's width does not explain. points (2, 3) the detected pair (e.g.
    ch_l, ch_r), prior (2, 3) the prior's; returns ((2,) float mm, each detection's image-plane (x, y)
    distance from its prior point moved outward along the prior pair's axis by half the change of the
    pair's separation; the detected separation / the prior's; (2, 2) those (x, y) differences). A mouth wider than the prior's leaves
    both residuals small; one corner moved by d (a wrong detection) leaves d / 2 on both, a feature
    found elsewhere (the mouth on the nostrils) its whole shift."""
    a = prior[0, :2] - prior[1, :2]
    w0 = max(float(np.linalg.norm(a)), 1e-9)
    u = a / w0
    w = float(np.linalg.norm(points[0, :2] - points[1, :2]))
    half = (w - w0) / 2
    d = np.stack([points[0, :2] - (prior[0, :2] + half * u), points[1, :2] - (prior[1, :2] - half * u)])
    return np.linalg.norm(d, axis=1), w / w0, d


def detect_eye(img: FrontalImage, en: np.ndarray, ex: np.ndarray, cfg: EvidenceConfig, side: str) -> list[Detection]:
    """The inner and outer corners of one eye's fissure (en_<side>, ex_<side>) from the colour image:
    the pixels of the window around the prior's en and ex (3,) head frame whose colour lies far from
    the window's median (the lids' skin: sclera, iris and lashes lie far), split by Otsu; the fissure
    is the component through the prior's eye centre, its corners the middles of the component's ends
    along the en-ex axis (mask_end, [register.evidence] corner_end_mm; 0: the extreme pixels). cfg: evidence_* keys."""
    names = (f"en_{side}", f"ex_{side}")
    mx, my = float(cfg.eye_margin_mm), float(cfg.eye_height_mm)
    lo = np.minimum(en[:2], ex[:2]) - [mx, my]
    hi = np.maximum(en[:2], ex[:2]) + [mx, my]
    rs, cs = _window(img, lo, hi)
    rgb, valid = img.rgb[rs, cs], img.valid[rs, cs]
    if valid.mean() < cfg.min_valid:
        return _reject(names, f"only {100 * valid.mean():.0f}% of the eye window has texture")
    L = lab(rgb)
    med = np.median(L[valid], axis=0)
    mad = np.median(np.abs(L[valid] - med), axis=0) * 1.4826 + np.array([2.0, 1.0, 1.0])
    score = np.sqrt((((L - med) / mad) ** 2).sum(-1))
    score = _smooth(score, valid, cfg.smooth_mm / img.pixel_mm)
    thr, sep = otsu_threshold(score[valid])
    rows, cols = np.indices(valid.shape)
    xy = img.xy(rows.ravel() + rs.start, cols.ravel() + cs.start).reshape(valid.shape + (2,))
    axis = (ex[:2] - en[:2]) / max(np.linalg.norm(ex[:2] - en[:2]), 1e-9)
    normal = np.array([-axis[1], axis[0]])
    across_signed = (xy - en[:2]) @ normal
    across = np.abs(across_signed)
    # the fissure lies along the prior's en-ex line: lid creases and brows above it are not searched
    mask = valid & (score > thr) & (across <= cfg.eye_band_mm)
    if cfg.eye_redness > 0 or cfg.eye_redness_medial > 0:
        # the caruncle (pink, between the sclera's end and the inner canthus) and the lids' rims are
        # redder than the lids' skin but not as far from it as the sclera: they belong to the fissure.
        # The caruncle's wedge narrows to the canthus, where the blur leaves it faint: medial of the
        # eye's centre a lower threshold (lateral, a low one takes the lower lid's rim: ex 0.3 mm low)
        red = _smooth((L[..., 1] - med[1]) / mad[1], valid, cfg.smooth_mm / img.pixel_mm)
        medial = (xy - (en[:2] + ex[:2]) / 2) @ axis < 0
        thr_red = np.where(medial, cfg.eye_redness_medial, cfg.eye_redness)
        mask |= valid & (thr_red > 0) & (red > thr_red) & (across <= cfg.eye_band_mm)

    # the sclera, iris and pupil differ from the lids in different ways: closing joins them into one fissure
    mask = close_mask(mask, cfg.eye_close_mm / img.pixel_mm) & valid
    centre = img.pixel((en + ex)[None] / 2)[0] - [rs.start, cs.start]
    comp = _component_near(mask, centre, cfg.seed_mm / img.pixel_mm)
    if comp is None:
        return _reject(names, "no eye fissure near the prior's eye")
    rr, cc = np.nonzero(comp)
    t = (xy[rr, cc] - en[:2]) @ axis
    width = float(t.max() - t.min())
    prior_width = float(np.linalg.norm(ex[:2] - en[:2]))
    ratio = width / prior_width
    # a fissure much wider or narrower than the prior's eye is lids, brows or shadow, not the eye
    fit = float(np.clip(1.0 - abs(ratio - 1.0) / cfg.eye_width_tolerance, 0.0, 1.0))
    conf = float(np.clip(sep / cfg.separation_full, 0.0, 1.0)) * fit
    why = f"fissure {width:.1f} mm wide (prior {prior_width:.1f}), separation {sep:.2f}"
    out = []
    for name, k, prior in ((names[0], int(np.argmin(t)), en), (names[1], int(np.argmax(t)), ex)):
        if _on_edge(rr[k], cc[k], comp.shape):
            out += _reject([name], "the fissure runs to the window's edge (the prior's eye is far off)")
            continue
        if across[rr[k], cc[k]] > cfg.eye_corner_band_mm:
            # the corners lie on the fissure's long axis: an extreme this far off the prior's en-ex line
            # is a lid's rim or lashes the closing joined (one ID scan: ex_r on the lower lid, 6 mm off)
            out += _reject([name], f"the fissure's end lies {across[rr[k], cc[k]]:.1f} mm off the prior's en-ex line")
            continue
        rc = (int(rr[k] + rs.start), int(cc[k] + cs.start))
        if cfg.corner_end_mm > 0:  # the middle of the fissure's end, on its edge
            sign = -1.0 if name == names[0] else 1.0
            te, se = mask_end(sign * t, across_signed[rr, cc], img.pixel_mm, cfg.corner_end_mm)
            q = en[:2] + sign * te * axis + se * normal
            rc = tuple(int(v) for v in np.round(img.pixel(q[None])[0]))
            p = _point_at_xy(img, q, rc)
        else:
            p = _point_at(img, rc)
        out.append(_checked(name, p, prior, conf, cfg.max_offset_mm, cfg.min_confidence, why))
    return out


def detect_mouth(img: FrontalImage, prior: dict, cfg: EvidenceConfig, mean_shape: dict | None = None) -> list[Detection]:
    """The mouth corners (ch_l, ch_r) and the lips' midpoints on the vermilion border (ls, li) from the
    colour image: the window around the prior's ch_l, ch_r, ls, li ({name: (3,)} head frame) split by
    Otsu on redness (Lab a*) plus darkness; the lips are the component through the prior's mouth
    centre, the corners the middles of its lateral ends (mask_end; corner_end_mm 0: the extreme pixels),
    ls and li its top and bottom at the midline. The corners, both found, are checked as a pair
    (pair_residuals: what the width change leaves, over [register.evidence] pair_residual_mm refused)
    and, with mean_shape ({name: (3,)} the prior's mean shape, head frame), their separation against
    the mean shape's (outside mouth_width_range refused): a mouth far wider than the prior fit's is
    kept when it is symmetric and of an adult's width, at the width factor's lower confidence. When a
    corner the pair refuses is the lips' colour's end, ls and li (the middle of that colour) are refused."""
    names = ("ch_l", "ch_r", "ls", "li")
    P = np.array([prior[n][:2] for n in names])
    m = float(cfg.mouth_margin_mm)
    lo, hi = P.min(0) - m, P.max(0) + m
    rs, cs = _window(img, lo, hi)
    rgb, valid = img.rgb[rs, cs], img.valid[rs, cs]
    if valid.mean() < cfg.min_valid:
        return _reject(names, f"only {100 * valid.mean():.0f}% of the mouth window has texture")
    L = lab(rgb)
    ref = valid.copy()
    med = np.median(L[ref], axis=0)
    mad = np.median(np.abs(L[ref] - med), axis=0) * 1.4826 + np.array([2.0, 1.0, 1.0])
    score = (L[..., 1] - med[1]) / mad[1] - cfg.lip_darkness * (L[..., 0] - med[0]) / mad[0]
    score = _smooth(score, valid, cfg.smooth_mm / img.pixel_mm)
    thr, sep = otsu_threshold(score[valid])
    mask = valid & (score > thr)
    import cv2

    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)).astype(bool)
    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)).astype(bool)
    centre = img.pixel(((prior["ls"] + prior["li"]) / 2)[None])[0] - [rs.start, cs.start]
    lips = _component_near(mask, centre, cfg.seed_mm / img.pixel_mm)
    if lips is None:
        return _reject(names, "no lips near the prior's mouth")
    comp = lips
    holes = enclosed_holes(valid) if cfg.mouth_holes_join else np.zeros_like(valid)
    if (holes & ~lips).any():
        # the slit between the lips is often a hole (a scanner does not see into the mouth's corners):
        # the mouth is the lips with the holes they touch, and its lateral ends are the commissures,
        # beyond the vermilion's tips (ls and li stay the lip colour's)
        _, pieces = cv2.connectedComponents((lips | holes).astype(np.uint8), connectivity=8)
        comp = pieces == pieces[lips][0]
    rr, cc = np.nonzero(comp)
    xy = img.xy(rr + rs.start, cc + cs.start)
    width = float(np.ptp(xy[:, 0]))
    prior_width = float(np.linalg.norm(P[0] - P[1]))
    fit = float(np.clip(1.0 - abs(width / prior_width - 1.0) / cfg.mouth_width_tolerance, 0.0, 1.0))
    conf = float(np.clip(sep / cfg.separation_full, 0.0, 1.0)) * fit
    why = f"lips {width:.1f} mm wide (prior {prior_width:.1f}), separation {sep:.2f}"
    picks = {"ch_l": (rr[np.argmax(xy[:, 0])], cc[np.argmax(xy[:, 0])]),
             "ch_r": (rr[np.argmin(xy[:, 0])], cc[np.argmin(xy[:, 0])])}
    lr, lc = np.nonzero(lips)
    lxy = img.xy(lr + rs.start, lc + cs.start)
    mid = (lxy[:, 0].max() + lxy[:, 0].min()) / 2
    column = np.abs(lxy[:, 0] - mid) <= cfg.midline_mm
    if column.any():
        # ls: the lowest of the columns' tops (the vermilion border dips at the philtrum between the
        # cupid's bow's peaks); li: the lowest of their bottoms
        ids = np.nonzero(column)[0]
        top = {}
        bottom = {}
        for i in ids:
            c = int(lc[i])
            if c not in top or lr[i] < lr[top[c]]:
                top[c] = i
            if c not in bottom or lr[i] > lr[bottom[c]]:
                bottom[c] = i
        k = int(max(top.values(), key=lambda i: (lr[i], -abs(lxy[i, 0] - mid))))
        picks["ls"] = (lr[k], lc[k])
        k = int(max(bottom.values(), key=lambda i: (lr[i], -abs(lxy[i, 0] - mid))))
        picks["li"] = (lr[k], lc[k])
    found, refused = {}, {}
    for name in names:
        if name not in picks:
            refused[name] = _reject([name], "no lip pixels at the midline")[0]
            continue
        r, c = (int(v) for v in picks[name])
        if _on_edge(r, c, comp.shape):
            refused[name] = _reject([name], "the lips run to the window's edge (the prior's mouth is far off)")[0]
            continue
        rc = (r + rs.start, c + cs.start)
        if name in ("ch_l", "ch_r") and cfg.corner_end_mm > 0:  # the middle of the mouth's lateral end, on its edge
            sign = 1.0 if name == "ch_l" else -1.0
            te, se = mask_end(sign * xy[:, 0], xy[:, 1], img.pixel_mm, cfg.corner_end_mm)
            q = np.array([sign * te, se])
            rc = tuple(int(v) for v in np.round(img.pixel(q[None])[0]))
            r, c = rc[0] - rs.start, rc[1] - cs.start
            inside = 0 <= r < holes.shape[0] and 0 <= c < holes.shape[1]
            p = _point_at_xy(img, q, rc, radius=4 if inside and holes[r, c] else 2)
        else:
            # a corner at a hole's end: the surface at the hole's rim next to it
            p = _point_at(img, rc, radius=4 if holes[r, c] else 2)
        found[name] = p
    residual, residual_xy = {}, {}
    if found.get("ch_l") is not None and found.get("ch_r") is not None:
        # both corners: each is judged by what the mouth's width change leaves (a symmetric pair), the
        # width itself once, by the confidence's width factor and against the mean shape's range
        res, _, residual_xy = pair_residuals(np.array([found["ch_l"], found["ch_r"]]), np.array([prior["ch_l"], prior["ch_r"]]))
        residual_xy = dict(zip(("ch_l", "ch_r"), residual_xy))
        # the better of the two explanations: the prior's corner moved by the width change, or the prior's
        # corner itself (a pair with one wrong corner: the other, on its prior point, is kept)
        residual = {n: min(float(r), float(np.linalg.norm(found[n][:2] - prior[n][:2])))
                    for n, r in zip(("ch_l", "ch_r"), res)}
        if mean_shape is not None:
            corners = float(np.linalg.norm(found["ch_l"][:2] - found["ch_r"][:2]))
            ratio = corners / max(float(np.linalg.norm(mean_shape["ch_l"][:2] - mean_shape["ch_r"][:2])), 1e-9)
            lo_w, hi_w = cfg.mouth_width_range
            if not lo_w <= ratio <= hi_w:
                # no adult mouth is that much wider or narrower than the mean shape's: not the corners
                for n in ("ch_l", "ch_r"):
                    point = found.pop(n)
                    refused[n] = Detection(n, point, 0.0, float(np.linalg.norm(point - prior[n])), False, "colour",
                                           f"corners {corners:.1f} mm apart, {ratio:.2f} of the mean shape's mouth "
                                           f"(outside {lo_w}-{hi_w})")
    # a corner the pair refuses that lies at the lips' colour's lateral end (not at a hole's beyond it) and
    # is wrong along x by over half pair_residual_mm: ls and li, the middle of that colour, move by half of it
    ends = {"ch_l": float(lxy[:, 0].max()), "ch_r": float(lxy[:, 0].min())}
    wrong_end = next((n for n in ("ch_l", "ch_r") if n in found and residual.get(n, 0.0) > cfg.pair_residual_mm
                      and abs(found[n][0] - ends[n]) <= cfg.corner_end_mm + 2 * img.pixel_mm
                      and abs(residual_xy[n][0]) > cfg.pair_residual_mm / 2), None)
    out = {}
    for name in ("ch_l", "ch_r", "ls", "li"):
        if name in refused:
            out[name] = refused[name]
        elif name in ("ls", "li") and found[name] is not None and wrong_end:
            # ls and li lie at the middle of the lips' colour: where a refused corner is that colour's end
            # (lip-coloured shadow beyond it), their column is off by half of what is wrong
            out[name] = Detection(name, found[name], 0.0, float(np.linalg.norm(found[name] - prior[name])), False,
                                  "colour", f"the lips' colour ends at a refused corner ({wrong_end}): their midline is off with it")
        else:
            out[name] = _checked(name, found[name], prior[name], conf, cfg.max_offset_mm, cfg.min_confidence, why,
                                 residual.get(name), cfg.pair_residual_mm)
    return [out[n] for n in names]


def enclosed_holes(valid: np.ndarray) -> np.ndarray:
    """(h, w) bool: the pixels without surface (not valid (h, w)) whose connected piece does not touch
    the window's border (holes inside the face, not the background around it)."""
    import cv2

    n, lab_img = cv2.connectedComponents((~valid).astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([lab_img[0], lab_img[-1], lab_img[:, 0], lab_img[:, -1]]))
    out = ~valid & (lab_img > 0)
    out &= ~np.isin(lab_img, border[border > 0])
    return out


def colour_features(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None, texture: np.ndarray | None,
                    prior: dict, cfg: EvidenceConfig, scene=None, scan_from_head: np.ndarray | None = None,
                    mean_shape: dict | None = None) -> tuple[list[Detection], FrontalImage | None]:
    """Every colour detection for a textured scan (vertices (n, 3) in the head frame, faces (m, 3),
    per-vertex uv (n, 2), texture (h, w, 3) uint8) against the prior fit's points {name: (3,) head
    frame} (en_l, en_r, ex_l, ex_r, ch_l, ch_r, ls, li). Returns (detections, the frontal image or
    None when the scan has no texture: the mouth's). scene, scan_from_head: see frontal_image; mean_shape:
    the prior's mean shape's points (the generic head's), see detect_mouth."""
    wanted = ("en_l", "en_r", "ex_l", "ex_r", "ch_l", "ch_r", "ls", "li")
    if uv is None or texture is None or len(faces) == 0:
        return _reject(wanted, "the scan has no texture"), None
    P = np.array([prior[n] for n in wanted])
    min_z = float(P[:, 2].min()) - float(cfg.depth_mm)

    def render(names, margin):
        # one image per feature (both eyes, the mouth): the nose and cheeks between them are not needed
        Q = np.array([prior[n] for n in names])
        half = (Q.max(0) - Q.min(0)) / 2 + margin + 2 * cfg.pixel_mm
        return frontal_image(vertices, faces, uv, texture, (Q.min(0) + Q.max(0)) / 2, float(half[0]), float(half[1]),
                             float(cfg.pixel_mm), min_z=min_z, scene=scene, scan_from_head=scan_from_head)
    eye_margin = np.array([cfg.eye_margin_mm, cfg.eye_height_mm, 0.0])
    out = []
    for side in "lr":
        img = render((f"en_{side}", f"ex_{side}"), eye_margin)
        out += detect_eye(img, prior[f"en_{side}"], prior[f"ex_{side}"], cfg, side)
    img = render(("ch_l", "ch_r", "ls", "li"), cfg.mouth_margin_mm)
    out += detect_mouth(img, prior, cfg, mean_shape)
    return out, img


def evidence_anchors(scan, similarity: np.ndarray, base: np.ndarray, head, cfg: EvidenceConfig,
                     skip: tuple[str, ...] = (), scene=None) -> tuple[dict, dict, list[Detection]]:
    """The colour detections of a textured scan (a Mesh, scan frame) against a prior fit base (n, 3)
    (scan frame; similarity (4, 4) head -> scan), those accepted and listed in cfg.landmarks (not in
    skip, e.g. the given points) as ({head vertex: (3,) scan position}, {name: (3,) scan position},
    every detection). Nothing without a texture or with cfg.enabled false. scene: the scan's
    RaycastingScene (scan frame), reused."""
    from ..mesh import apply_transform

    if not cfg.enabled or scan.texture is None or scan.uv is None or scan.is_point_cloud:
        return {}, {}, []
    lm = head.points("landmarks")
    Sinv = np.linalg.inv(similarity)
    prior = {n: apply_transform(Sinv, base[lm[n]][None])[0] for n in ("en_l", "en_r", "ex_l", "ex_r", "ch_l", "ch_r", "ls", "li")}
    mean_shape = {n: head.vertices[lm[n]] for n in ("ch_l", "ch_r")}  # the prior's mean is the generic head
    dets, _ = colour_features(apply_transform(Sinv, scan.vertices), scan.faces, scan.uv, scan.texture, prior, cfg,
                              scene=scene, scan_from_head=similarity, mean_shape=mean_shape)
    use = [d for d in dets if d.accepted and d.name in cfg.landmarks and d.name not in skip]
    points = {d.name: apply_transform(similarity, d.point[None])[0] for d in use}
    return {lm[n]: p for n, p in points.items()}, points, dets


def detections_report(dets: list[Detection], used: dict) -> dict:
    """{name: {found, confidence, offset_mm, used, why}} of the detections (report.json output)."""
    return {d.name: {"found": d.point is not None, "confidence": round(d.confidence, 3),
                     "offset_mm": None if not np.isfinite(d.offset_mm) else round(d.offset_mm, 2),
                     "accepted": d.accepted, "used": d.name in used, "why": d.why} for d in dets}
