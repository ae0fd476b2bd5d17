"""The face's midline profile (beyond the paper): the scan cut by the fitted head's mid-sagittal plane,
and the profile landmarks found on it directly (the pronasale, the stomion).

A closest-point fit of a template, even inside a shape prior, can settle with a feature one step off
along the surface (the model's mouth on the scan's chin-lip fold, its nose tip on the upper lip): the
surface distance is small either way. On the profile the nose tip is the front-most point and the
closed lips' line the sharpest crease below it: both are found on the scan whatever the model's error,
and `fit_scan` re-fits the prior to them when the model disagrees by more than a few millimetres.

The keys are those of [register.profile] (ProfileConfig).
Frames: "head frame" is the generic head's (MakeHuman: x to the subject's left, y up, z forward)
under the current similarity; the functions take scan geometry already mapped into it.
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import minimum_filter1d

from ..mesh import apply_transform
from .config import ProfileConfig

def plane_section(vertices: np.ndarray, faces: np.ndarray, normal: np.ndarray, offset: float = 0.0) -> np.ndarray:
    """(k, 3) points where the triangle mesh (vertices (n, 3), faces (m, 3)) crosses the plane
    normal . x = offset: one point per crossing edge of each crossing triangle (shared edges twice)."""
    d = vertices @ np.asarray(normal, np.float64) - offset
    side = d[faces] > 0
    cross = faces[side.any(1) & ~side.all(1)]
    if not len(cross):
        return np.zeros((0, 3))
    a = cross.reshape(-1)
    b = np.roll(cross, -1, axis=1).reshape(-1)
    da, db = d[a], d[b]
    e = (da > 0) != (db > 0)
    a, b, da, db = a[e], b[e], da[e], db[e]
    t = da / (da - db)
    return vertices[a] + t[:, None] * (vertices[b] - vertices[a])


def midline_profile(points: np.ndarray, y_range: tuple[float, float], bin_mm: float, max_gap_mm: float,
                    smooth_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The front-most depth per height of points (k, 2) = (y, z) on the midline: (y (b,) bin centres,
    top to bottom; z (b,) smoothed depth; valid (b,) bool: a bin with data or a gap up to max_gap_mm
    filled linearly). Bins with nothing near stay invalid (z NaN)."""
    from scipy.ndimage import gaussian_filter1d

    y0, y1 = float(min(y_range)), float(max(y_range))
    n = max(int(np.ceil((y1 - y0) / bin_mm)), 1)
    y = y1 - (np.arange(n) + 0.5) * bin_mm  # top to bottom
    z = np.full(n, -np.inf)
    ins = (points[:, 0] >= y0) & (points[:, 0] < y1)
    idx = np.clip(((y1 - points[ins, 0]) / bin_mm).astype(np.int64), 0, n - 1)
    np.maximum.at(z, idx, points[ins, 1])  # the front-most surface (not a nostril's inside)
    has = np.isfinite(z)
    if has.sum() < 2:
        return y, np.full(n, np.nan), np.zeros(n, bool)
    i = np.arange(n)
    k = np.nonzero(has)[0]
    filled = np.interp(i, k, z[k])
    # a gap (under the nose, where the scanner's camera does not see) is bridged only when short:
    # each bin's nearest data bins above and below, and the stretch between them
    above = np.maximum.accumulate(np.where(has, i, -1))
    below = np.minimum.accumulate(np.where(has, i, n)[::-1])[::-1]
    valid = has | ((above >= 0) & (below < n) & ((below - above - 1) * bin_mm <= max_gap_mm))
    zs = gaussian_filter1d(filled, smooth_mm / bin_mm, mode="nearest")
    return y, np.where(valid, zs, np.nan), valid


def notch_depth(z: np.ndarray, valid: np.ndarray, halfwidth: int) -> np.ndarray:
    """(b,) how far each profile bin lies behind both of its neighbours halfwidth bins above and below
    (the smaller of the two rises): a crease such as the closed lips' line is deep at a small
    halfwidth; a broad hollow (the chin-lip fold) is not, nor a one-sided corner (where the columella
    meets the upper lip). 0 where a neighbour is missing."""
    d = np.zeros(len(z))
    if len(z) <= 2 * halfwidth:
        return d
    mid = slice(halfwidth, len(z) - halfwidth)
    up, down = z[: len(z) - 2 * halfwidth], z[2 * halfwidth:]
    ok = valid[: len(z) - 2 * halfwidth] & valid[2 * halfwidth:] & valid[mid]
    d[mid] = np.where(ok, np.minimum(up, down) - z[mid], 0.0)
    return d


def bins_within(y: np.ndarray, mm: float) -> int:
    """How many of the profile's bins (heights y (b,), evenly spaced) span mm, at least 1."""
    bin_mm = float(abs(y[1] - y[0])) if len(y) > 1 else 1.0
    return max(1, int(round(mm / bin_mm)))


def crease_candidates(y: np.ndarray, z: np.ndarray, valid: np.ndarray, y_prn: float, cfg: ProfileConfig) -> list[tuple]:
    """[(y, z)] the creases of the profile (y (b,) top to bottom, z (b,), valid (b,)) that may be the
    lips' line, deepest first: local maxima of notch_depth (at notch_mm) from
    sto_below_prn_mm[0] to [1] below the nose tip's height y_prn, sto_separation_mm
    apart, at most sto_candidates; none unless the deepest is notch_min_mm deep, the
    others at least sto_other_min_mm. Where the columella meets the upper lip the profile can
    crease about as deep as between the lips, and the lips' line is narrow: a cut a fraction of a
    millimetre aside halves its depth (one scan: 0.41 and 0.16 mm, as rounding moved the fit). So the
    fit tries the others too, and the scan decides."""
    d = notch_depth(z, valid, bins_within(y, cfg.notch_mm))
    lo, hi = cfg.sto_below_prn_mm
    below = y_prn - y
    cand = np.where((below >= lo) & (below <= hi), d, 0.0)
    left, right = np.r_[-np.inf, cand[:-1]], np.r_[cand[1:], -np.inf]
    peaks = np.nonzero((cand >= left) & (cand > right) & (cand >= cfg.sto_other_min_mm))[0]
    peaks = peaks[np.argsort(-cand[peaks], kind="stable")]
    if not len(peaks) or cand[peaks[0]] < cfg.notch_min_mm:
        return []
    out: list[int] = []
    for i in peaks:
        if len(out) == int(cfg.sto_candidates):
            break
        if all(abs(y[i] - y[j]) >= cfg.sto_separation_mm for j in out):
            out.append(int(i))
    return [(float(y[i]), float(z[i])) for i in out]


def profile_landmarks(y: np.ndarray, z: np.ndarray, valid: np.ndarray, prn_guess_y: float, cfg: ProfileConfig) -> dict:
    """{name: (y, z)} found on the profile (y (b,) top to bottom, z (b,), valid (b,)): prn, the
    front-most point within prn_window_mm of prn_guess_y; sto, the deepest crease below it
    (crease_candidates' first; an open mouth or a hole there gives none), and sto_candidates, all of
    them [(y, z)]; with pg_enabled, pg_candidates, the chin below each (chin_point, or None),
    and pg, the first's."""
    if valid.sum() < cfg.min_points:
        return {}
    win = valid & (np.abs(y - prn_guess_y) <= cfg.prn_window_mm)
    if not win.any():
        return {}
    i_prn = int(np.argmax(np.where(win, z, -np.inf)))
    out = {"prn": (float(y[i_prn]), float(z[i_prn]))}
    creases = crease_candidates(y, z, valid, float(y[i_prn]), cfg)
    if creases:
        out["sto"], out["sto_candidates"] = creases[0], creases
    if cfg.pg_enabled and creases:
        # the chin below each candidate lips' line (below a wrong one it can be the lower lip)
        out["pg_candidates"] = [chin_point(y, z, valid, c[0], cfg) for c in creases]
        if out["pg_candidates"][0] is not None:
            out["pg"] = out["pg_candidates"][0]
    return out


def chin_point(y: np.ndarray, z: np.ndarray, valid: np.ndarray, y_sto: float, cfg: ProfileConfig) -> tuple | None:
    """(y, z) the chin's front-most profile point (the pogonion) below the lips' line at height y_sto:
    the chin-lip fold is the first point from pg_below_sto_mm[0] down that lies deepest within
    pg_fold_mm above and below; the pogonion the front-most point from there down to [1],
    when it bulges pg_bulge_mm in front of the fold and is not the window's lower edge (the
    profile ends there, or the chin is cut off); else None."""
    lo, hi = cfg.pg_below_sto_mm
    below = y_sto - y
    win = np.nonzero(valid & (below >= lo) & (below <= hi))[0]
    if len(win) < 3:
        return None
    k = bins_within(y, cfg.pg_fold_mm)
    zw = np.where(valid, z, np.inf)
    deepest = win[zw[win] <= minimum_filter1d(zw, 2 * k + 1, mode="constant", cval=np.inf)[win]]
    if not len(deepest):
        return None
    fold = deepest[0]
    rest = win[win > fold]  # y runs top to bottom: below the fold
    if len(rest) < 2:
        return None
    i = rest[int(np.argmax(z[rest]))]
    if i == rest[-1] or not valid[i + 1] or z[i] - z[fold] < cfg.pg_bulge_mm:
        return None
    return float(y[i]), float(z[i])


def scan_profile_landmarks(scan_vertices: np.ndarray, scan_faces: np.ndarray | None, head_from_scan: np.ndarray,
                           model_landmarks: dict, cfg: ProfileConfig) -> dict:
    """{name: (3,) head-frame position} of the profile landmarks of a scan (vertices (n, 3) and faces
    (m, 3), or None for a point cloud) mapped into the head frame by head_from_scan (4x4); the profile
    spans the model's nasion to its gnathion (model_landmarks {name: (3,)} head frame) with a margin.
    With a stomion, "sto_candidates" (k, 3) holds every crease that may be it, deepest (sto) first,
    and "pg_candidates" [(3,) or None] the chin below each (pg: the first's)."""
    V = apply_transform(head_from_scan, scan_vertices)
    if scan_faces is not None and len(scan_faces):
        P = plane_section(V, scan_faces, np.array([1.0, 0.0, 0.0]))
    else:
        P = V[np.abs(V[:, 0]) < cfg.cloud_halfwidth_mm]
    if len(P) < cfg.min_points or not {"n", "gn", "prn"} <= set(model_landmarks):
        return {}
    m = cfg.margin_mm
    y_top, y_bottom = model_landmarks["n"][1] + m, model_landmarks["gn"][1] - cfg.margin_below_mm
    # only the face's front: behind the nasion-gnathion depth the cut runs through the cheeks' shadow
    front = P[:, 2] > min(model_landmarks["n"][2], model_landmarks["gn"][2]) - cfg.depth_mm
    y, z, valid = midline_profile(P[front][:, 1:], (y_bottom, y_top), cfg.bin_mm,
                                  cfg.max_gap_mm, cfg.smooth_mm)
    found = profile_landmarks(y, z, valid, float(model_landmarks["prn"][1]), cfg)
    out = {n: np.array([0.0, *found[n]]) for n in ("prn", "sto", "pg") if n in found}
    if "sto_candidates" in found:
        out["sto_candidates"] = np.array([[0.0, yy, zz] for yy, zz in found["sto_candidates"]])
    if "pg_candidates" in found:
        out["pg_candidates"] = [None if c is None else np.array([0.0, *c]) for c in found["pg_candidates"]]
    return out
