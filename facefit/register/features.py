"""Feature points (registration step 3): named points from a landmark file matched to the generic
head's annotations, or found automatically from a coarse-to-fine fit and refined on local geometry."""
from __future__ import annotations

import numpy as np

from ..errors import FacefitError
from .config import FeaturesConfig


def model_points(head) -> dict[str, int]:
    """{name: head vertex index} of every named point of the model: the 38 Farkas landmarks and the
    83 feature points (landmark names win where both name the same vertex)."""
    out = {}
    for kind in ("feature_points", "landmarks"):
        try:
            out.update(head.points(kind))
        except FacefitError:
            continue
    if not out:
        raise FacefitError("the generic head has no feature points or landmarks: add facefit/data/*.json")
    return out


def match_landmarks(landmarks: dict, head) -> tuple[list[str], np.ndarray, np.ndarray, list[str]]:
    """Pair given landmarks {name: (3,)} with the model's points.

    Returns (names, head indices (k,), positions (k, 3), unknown names). FacefitError when nothing
    matches or a position is not three finite numbers."""
    known = model_points(head)
    names, idx, pos, unknown = [], [], [], []
    for name, p in landmarks.items():
        p = np.asarray(p, np.float64).reshape(-1)
        if name not in known:
            unknown.append(name)
            continue
        if p.shape != (3,) or not np.isfinite(p).all():
            raise FacefitError(f"landmark '{name}' is {p.tolist()}, not three finite numbers: fix the landmark file")
        names.append(name)
        idx.append(known[name])
        pos.append(p)
    if not names:
        raise FacefitError(f"none of the landmarks {sorted(landmarks)[:6]} is a model point: use the Farkas "
                           "names (prn, en_l, ...) or the model's feature-point names")
    idx = np.array(idx, np.int64)
    # two names for one vertex (a landmark that is also a feature point): keep the first
    _, first = np.unique(idx, return_index=True)
    first = np.sort(first)
    return [names[i] for i in first], idx[first], np.array(pos)[first], unknown


def check_on_surface(names: list[str], positions: np.ndarray, surface, max_mm: float,
                     max_far_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Distances (k,) of given landmarks (k, 3) to the scan surface and a keep mask (k,) bool.

    A landmark farther than max_mm is dropped (it may sit in a scan hole, e.g. the vertex `v` on an
    unscanned crown); more than max_far_fraction of them far off means a wrong frame or units: FacefitError."""
    d = surface.closest(positions)["distance"]
    far = d > max_mm
    if far.sum() > max_far_fraction * len(d):
        worst = np.nonzero(far)[0][np.argsort(-d[far])][:3]
        desc = ", ".join(f"{names[i]} ({d[i]:.1f} mm)" for i in worst)
        raise FacefitError(f"{int(far.sum())} of {len(d)} landmarks are far off the scan surface, e.g. {desc}: "
                           "give landmarks in the scan's frame, or check --units")
    return d, ~far


def refine_prominence(point: np.ndarray, scan_points: np.ndarray, forward: np.ndarray, radius: float) -> np.ndarray:
    """The scan point within radius of point (3,) that sticks out farthest along forward (3,) (nose tip)."""
    near = np.einsum("ij,ij->i", scan_points - point, scan_points - point) <= radius * radius
    if not near.any():
        return point
    cand = scan_points[near]
    return cand[int(np.argmax(cand @ forward))]


def automatic_feature_points(fitted: np.ndarray, head, surface, forward: np.ndarray, cfg: FeaturesConfig) -> dict:
    """{name: (3,)} for every model point, read from a fitted generic head (n, 3) in the scan frame,
    snapped to the scan surface; the nose tip is refined to the most prominent nearby scan point."""
    from scipy.spatial import cKDTree

    pts = model_points(head)
    names = list(pts)
    P = fitted[[pts[n] for n in names]]
    c = surface.closest(P)
    snap = np.where((c["distance"] < cfg.snap_max_mm)[:, None], c["point"], P)
    # points snapped onto one spot (nearest vertices of a sparse cloud) would make the warp singular
    pairs = cKDTree(snap).query_pairs(cfg.snap_min_separation_mm, output_type="ndarray")
    if len(pairs):
        snap[np.unique(pairs)] = P[np.unique(pairs)]
    out = dict(zip(names, snap))
    if "prn" in out and cfg.prn_refine_mm > 0:
        out["prn"] = refine_prominence(out["prn"], surface.mesh.vertices, forward, cfg.prn_refine_mm)
    return out
