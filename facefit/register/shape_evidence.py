"""Feature points from the scan's own geometry (beyond the paper): the nose tip (pronasale) and the
subnasale found on the scan's surface, each with a confidence and checked against the prior fit's point.

The colour evidence (evidence.py) needs a texture; structured-light scans often have none, and the nose
shows no colour edge at all. The shape prior puts the nose tip where a MakeHuman nose has it, while the
tip is the scan's own extreme along one direction. The nose tip is Farkas' pronasale, "the most
protruded point of the nasal tip, in lateral view of the rest position of the head": the apex along
the forward axis of the prior fit's own Frankfurt frame (its tragions and orbitales; prn_pitch_deg =
0), as the generic head's annotation (its front-most vertex) and james's markup (its surface faces
forward there) have it. A simulated subject's truth vertex is the generic's vertex carried by the
targets: on the tip's lower slope, 2.6-3.4 mm below the pronasale (the detector before took the apex
16 degrees down to reach it). The subnasale is the profile's deepest point behind the chord from the
nose tip to the upper lip's front, the rule that annotated it on the generic head
(tools/annotate_generic.py), applied to the scan's midline profile.

Measured (docs/registration_ood.md, "The nose tip's and the chin's definitions"): in the automatic fits
of 24 ID and 24 OOD scans prn 0.22 and 0.41 mm from the pronasale (the 16-degree apex 2.58, 3.16 mm);
james 1.52 mm from its markup (2.11). Measured alone before, against the truth vertex ("Geometric evidence";
tools/bench_shape_evidence.py): the 16-degree apex 0.70 mm against the fit's 1.99. Detectors tried and
left out (worse than the prior, on the truth surface itself): the inner canthi and mouth corners as
the deepest points under a local plane (2.6-4 mm against 1.7-3.1), the alae as the most lateral points
(2.4-3.0 against 1.3-1.7), ls, li, pg, gn as extremes along a direction, sn as the profile's sharpest
corner (2.5-2.7 mm).

Frames: "head frame" is the generic head's (x the subject's left, y up, z forward) under the fit's
similarity; the functions take geometry already mapped into it. The keys are those of
[register.shape_evidence] (ShapeEvidenceConfig).
"""
from __future__ import annotations

import numpy as np

from .config import ShapeEvidenceConfig
from .evidence import Detection

SHAPE_NAMES = ("prn", "sn")  # what this module can detect ([register.shape_evidence] landmarks: a subset)


def tip_direction(pitch_deg: float) -> np.ndarray:
    """(3,) the head frame's forward axis z tilted down by pitch_deg about x (towards -y)."""
    t = np.radians(pitch_deg)
    return np.array([0.0, -np.sin(t), np.cos(t)])


def apex_along(points: np.ndarray, direction: np.ndarray, apex_mm: float) -> np.ndarray:
    """(3,) the apex along direction (3,) of the surface sampled by points (k, 3): the height over the
    plane across direction fitted by a quadric to the points within apex_mm of the highest, its
    maximum when the quadric is a cap (else the highest point). Scanner noise moves the single highest
    sample of a flat tip by a millimetre sideways; the quadric's apex moves little."""
    d = np.asarray(direction, np.float64)
    h = points @ d
    top = points[np.argmax(h)]
    sel = points[h >= h.max() - apex_mm]
    if len(sel) < 8:
        return top.copy()
    a = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(d, a)
    u, v, w = (sel - top) @ a, (sel - top) @ b, (sel - top) @ d
    A = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], 1)
    c, *_ = np.linalg.lstsq(A, w, rcond=None)
    H = np.array([[2 * c[0], c[1]], [c[1], 2 * c[2]]])
    if np.linalg.eigvalsh(H).max() >= 0:  # not a cap: no apex
        return top.copy()
    uv = np.linalg.solve(H, -c[3:5])
    if np.hypot(*uv) > np.sqrt(np.ptp(u) ** 2 + np.ptp(v) ** 2) / 2:  # the apex outside the points fitted
        return top.copy()
    wv = c[0] * uv[0] ** 2 + c[1] * uv[0] * uv[1] + c[2] * uv[1] ** 2 + c[3] * uv[0] + c[4] * uv[1] + c[5]
    return top + uv[0] * a + uv[1] * b + wv * d


def nose_tip(vertices: np.ndarray, prior: np.ndarray, direction: np.ndarray,
             cfg: ShapeEvidenceConfig) -> tuple[np.ndarray | None, float, str]:
    """(point (3,) or None, prominence mm, why): the scan's apex along direction (3,) among its
    vertices (n, 3) within window_mm of the prior's nose tip (3,) (all head frame), and how far it
    stands out beyond the window's median along direction (a nose: 1-2.5 mm). When the highest point
    lies within edge_mm of the window's rim the window is moved onto it, up to climb_steps times (the
    prior's tip lies 3-5 mm below the pronasale on some faces); None when it still lies at the rim: the
    windows hold no tip (a slope, a plane, or the prior far off)."""
    centre = np.asarray(prior, np.float64)
    for step in range(cfg.climb_steps + 1):
        r = np.linalg.norm(vertices - centre, axis=1)
        W, rW = vertices[r < cfg.window_mm], r[r < cfg.window_mm]
        if len(W) < cfg.min_points:
            return None, 0.0, f"only {len(W)} scan points near the prior's nose tip"
        h = W @ direction
        top = int(np.argmax(h))
        if rW[top] <= cfg.window_mm - cfg.edge_mm:
            break
        centre = W[top]
    else:
        return None, 0.0, "the highest point is at the window's rim: no tip near the prior's"
    p = apex_along(W, direction, cfg.apex_mm)
    prominence = float(p @ direction - np.median(h))
    return p, prominence, (f"apex {prominence:.1f} mm beyond the window's median, {cfg.prn_pitch_deg:g} degrees below "
                           f"forward" + (f" ({step} window moves)" if step else ""))


def farkas_pronasale(vertices: np.ndarray, faces: np.ndarray, near: np.ndarray, window_mm: float = 8.0,
                     apex_mm: float = 1.5, edge_mm: float = 0.5) -> np.ndarray:
    """(3,) Farkas' pronasale on a surface (vertices (n, 3) in the head's own Frankfurt frame: x left,
    y up, z forward; faces (m, 3)): "the most protruded point of the nasal tip, in lateral view of the
    rest position of the head", the apex along z within window_mm of near (3,) (apex_along on the
    surface split to edge_mm edges). What the benchmarks measure the nose tip against: a simulated
    subject's truth vertex (the generic's front-most vertex carried by the targets) lies 2.6-3.4 mm
    below it, on the tip's lower slope (docs/registration_ood.md, "The nose tip's definition")."""
    import trimesh

    V = np.asarray(vertices, np.float64)
    c = np.asarray(near, np.float64)
    keep_v = np.linalg.norm(V - c, axis=1) < 2.0 * window_mm
    keep_f = keep_v[faces].all(1)
    tv, _ = trimesh.remesh.subdivide_to_size(V[keep_v], (np.cumsum(keep_v) - 1)[faces[keep_f]], edge_mm)
    tv = np.asarray(tv)
    return apex_along(tv[np.linalg.norm(tv - c, axis=1) < window_mm], np.array([0.0, 0.0, 1.0]), apex_mm)


def front_profile(vertices: np.ndarray, faces: np.ndarray | None, x_mm: float, y_range: tuple[float, float],
                  min_z: float, cfg: ShapeEvidenceConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(y (b,) top to bottom, z (b,), valid (b,)): the front-most depth per height of the scan
    (vertices (n, 3) head frame, faces (m, 3) or None for a point cloud) along the sagittal line
    x = x_mm, every profile_bin_mm, in front of min_z. A mesh is ray cast along -z (the first hit is the
    face's front: a plane section's crossings are as sparse as the mesh's edges and include the
    nostrils' and mouth's insides); a cloud gives the front-most of its points within
    cloud_halfwidth_mm of the line per bin (profile.midline_profile). Smoothed by profile_smooth_mm."""
    from scipy.ndimage import gaussian_filter1d

    from .profile import midline_profile

    y0, y1 = float(min(y_range)), float(max(y_range))
    if faces is None or not len(faces):
        P = vertices[(np.abs(vertices[:, 0] - x_mm) < cfg.cloud_halfwidth_mm) & (vertices[:, 2] > min_z)]
        return midline_profile(P[:, 1:], (y0, y1), cfg.profile_bin_mm, cfg.profile_max_gap_mm, cfg.profile_smooth_mm)
    import open3d as o3d

    n = max(int(np.ceil((y1 - y0) / cfg.profile_bin_mm)), 1)
    y = y1 - (np.arange(n) + 0.5) * cfg.profile_bin_mm
    z_start = float(vertices[:, 2].max()) + 10.0
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32))
    rays = np.zeros((n, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = x_mm, y, z_start, -1.0
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    z = z_start - t
    valid = np.isfinite(z) & (z > min_z)
    if valid.sum() < 2:
        return y, np.full(n, np.nan), valid
    i = np.arange(n)
    k = np.nonzero(valid)[0]
    zs = gaussian_filter1d(np.interp(i, k, z[k]), cfg.profile_smooth_mm / cfg.profile_bin_mm, mode="nearest")
    return y, np.where(valid, zs, np.nan), valid


def deepest_behind_chord(y: np.ndarray, z: np.ndarray, valid: np.ndarray, a: np.ndarray, b: np.ndarray,
                         plateau_mm: float) -> tuple[np.ndarray | None, float]:
    """((y, z) or None, depth mm): where the profile (y (b,) top to bottom, z (b,), valid (b,)) lies
    deepest behind the chord between its points a and b (2,) = (y, z), strictly between their heights,
    and how deep. The columella meets the lip in a rounded corner whose depth behind the chord is flat
    over 2-3 mm: the point is the middle of the run of bins within plateau_mm of the deepest, on the
    profile (the deepest bin alone wanders along that run: 10 calibration subjects 1.1 mm from the
    annotated subnasale, the run's middle 0.7 mm)."""
    lo, hi = sorted((float(a[0]), float(b[0])))
    between = valid & (y > lo) & (y < hi)
    if not between.any() or hi - lo < 1e-6:
        return None, 0.0
    zc = a[1] + (y - a[0]) * (b[1] - a[1]) / (b[0] - a[0])
    depth = np.where(between, zc - z, -np.inf)
    i = int(np.argmax(depth))
    near = depth >= depth[i] - plateau_mm
    j0, j1 = i, i  # the run through the deepest bin
    while j0 > 0 and near[j0 - 1]:
        j0 -= 1
    while j1 < len(y) - 1 and near[j1 + 1]:
        j1 += 1
    yc = float(y[j0:j1 + 1].mean())
    k = np.nonzero(valid)[0]
    return np.array([yc, float(np.interp(-yc, -y[k], z[k]))]), float(depth[i])


def front_most(y: np.ndarray, z: np.ndarray, valid: np.ndarray, lo: float, hi: float) -> int | None:
    """The valid profile bin between heights lo and hi with the largest z (None: none there)."""
    win = valid & (y >= lo) & (y <= hi)
    return int(np.argmax(np.where(win, z, -np.inf))) if win.any() else None


def tangent_bin(y: np.ndarray, z: np.ndarray, valid: np.ndarray, origin: np.ndarray, lo: float, hi: float,
                upward: bool) -> int | None:
    """The valid profile bin (y (b,), z (b,), valid (b,)) between heights lo and hi that a line from
    origin (2,) = (y, z) touches from the front: the one seen furthest forward from origin, looking up
    (upward) or down. With origin the upper lip's front, the nose's underside where the line from the lip
    is tangent to it (None: no bin there)."""
    win = valid & (y >= lo) & (y <= hi) & ((y > origin[0]) if upward else (y < origin[0]))
    if not win.any():
        return None
    angle = np.arctan2(z - origin[1], np.abs(y - origin[0]))
    return int(np.argmax(np.where(win, angle, -np.inf)))


def subnasale(vertices: np.ndarray, faces: np.ndarray | None, prn: np.ndarray, prior: dict,
              cfg: ShapeEvidenceConfig) -> tuple[np.ndarray | None, float, str]:
    """(point (3,) or None, chord depth mm, why): the subnasale on the scan's profile through the nose
    tip prn (3,) (its x: the nose tip lies on the face's midline), the deepest point behind the chord
    from prn to the upper lip, ls_below_prn_mm below prn: its front-most profile point (sn_chord
    "front", as tools/annotate_generic.py annotated the generic head) or where the line from prn touches
    it ("tangent"). prior {name: (3,)}: the prior fit's sn and ls (head frame)."""
    lo, hi = cfg.ls_below_prn_mm
    y_top = float(prn[1])
    y_bottom = min(float(prior["ls"][1]), y_top - hi) - cfg.window_mm
    y, z, valid = front_profile(vertices, faces, float(prn[0]), (y_bottom, y_top + cfg.profile_bin_mm),
                                float(prn[2]) - cfg.profile_depth_mm, cfg)
    i_ls = front_most(y, z, valid, y_top - hi, y_top - lo)
    if i_ls is None:
        return None, 0.0, "no upper lip on the profile below the nose tip"
    top = np.array([y_top, prn[2]])
    if cfg.sn_chord == "tangent":
        # the chord's lower end where the line from the tip touches the upper lip: a receding or
        # sloping lip has no front-most point below a short nose but the window's top, on the nose's
        # underside (james: 0.2 mm deep, refused); searched no lower than window_mm under the prior's ls
        # (below it the lower lip may stand further forward)
        i_touch = tangent_bin(y, z, valid, top, max(y_top - hi, float(prior["ls"][1]) - cfg.window_mm), y_top - lo,
                              upward=False)
        i_ls = i_ls if i_touch is None else i_touch
    yz, depth = deepest_behind_chord(y, z, valid, top, np.array([y[i_ls], z[i_ls]]), cfg.sn_plateau_mm)
    if yz is None:
        return None, 0.0, "no profile between the nose tip and the upper lip"
    holes = y[~valid & (y < y_top) & (y > y[i_ls])]
    if len(holes) and np.abs(holes - yz[0]).min() <= cfg.hole_margin_mm:
        # the deepest point on a hole's rim is the hole's (the scanner missed the nose's underside), not sn
        return None, 0.0, "the deepest point is at a hole in the profile (the nose's underside unscanned)"
    return np.array([float(prn[0]), *yz]), depth, f"{depth:.1f} mm behind the nose tip - upper lip chord"


def densified(vertices: np.ndarray, faces: np.ndarray, max_edge_mm: float, max_rounds: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n', 3), faces (m', 3)): the mesh (vertices (n, 3), faces (m, 3)) split by midpoint
    subdivision until its median edge is under max_edge_mm (at most max_rounds rounds: 64 x the
    triangles). A coarse scan (james: 4.3 mm edges) has a handful of vertices on the nose tip; on its
    facets split the apex's quadric has points to fit."""
    from .decimate import subdivide_midpoint

    if not len(faces):
        return vertices, faces
    e = np.linalg.norm(vertices[faces] - vertices[np.roll(faces, 1, axis=1)], axis=2)
    rounds = int(np.clip(np.ceil(np.log2(max(float(np.median(e)), 1e-9) / max_edge_mm)), 0, max_rounds))
    if rounds == 0:
        return vertices, faces
    V, F, _ = subdivide_midpoint(vertices, faces, None, rounds)
    return V, F


def checked(name: str, point: np.ndarray | None, prior: np.ndarray, strength: float, full: float,
            max_offset_mm: float, cfg: ShapeEvidenceConfig, why: str) -> Detection:
    """A geometric Detection of point (3,) against the prior's point (3,): its confidence strength /
    full (clipped to 1), falling linearly with the offset from the prior (to half at max_offset_mm);
    accepted when found, within max_offset_mm and at least min_confidence."""
    if point is None:
        return Detection(name, None, 0.0, float("nan"), False, "geometry", why)
    off = float(np.linalg.norm(point - prior))
    conf = float(np.clip(strength / full, 0.0, 1.0) * np.clip(1.0 - 0.5 * off / max_offset_mm, 0.0, 1.0))
    if off > max_offset_mm:
        return Detection(name, point, conf, off, False, "geometry", f"{off:.1f} mm from the prior's point (over {max_offset_mm})")
    if conf < cfg.min_confidence:
        return Detection(name, point, conf, off, False, "geometry", f"weak evidence ({why}, confidence {conf:.2f})")
    return Detection(name, point, conf, off, True, "geometry", why)


def shape_features(vertices: np.ndarray, faces: np.ndarray | None, prior: dict,
                   cfg: ShapeEvidenceConfig, frankfurt: np.ndarray | None = None) -> list[Detection]:
    """Every geometric detection (prn, sn) on a scan (vertices (n, 3) head frame, faces (m, 3) or None)
    against the prior fit's points {name: (3,) head frame} (prn, sn, ls). frankfurt (3, 3): rows the
    Frankfurt frame's axes in the head frame (the generic's is pitched 1 degree against its mesh), in
    which the nose tip's direction is taken; None: the head frame's own."""
    out = []
    d = tip_direction(cfg.prn_pitch_deg)
    prn, prominence, why = nose_tip(vertices, prior["prn"], d if frankfurt is None else np.asarray(frankfurt).T @ d, cfg)
    out.append(checked("prn", prn, prior["prn"], prominence, cfg.prominence_full_mm, cfg.prn_max_offset_mm, cfg, why))
    if prn is None or not out[0].accepted:
        out.append(Detection("sn", None, 0.0, float("nan"), False, "geometry", "needs the nose tip"))
        return out
    sn, depth, why = subnasale(vertices, faces, prn, prior, cfg)
    out.append(checked("sn", sn, prior["sn"], depth, cfg.chord_depth_full_mm, cfg.max_offset_mm, cfg, why))
    return out


def fitted_frankfurt(vertices: np.ndarray, head, max_deg: float) -> np.ndarray:
    """(3, 3) rows x, y, z: the Frankfurt frame of a fitted head (vertices (n, 3) in the generic's frame
    under the fit's similarity) from its own tragions and orbitales, or the generic's (its mesh axes
    pitched 1 degree) when the two part by more than max_deg (ears gone astray). The prior's shape turns
    the face against its similarity: the similarity's frame is pitched 1.2 (sd 3.3, at most 9) degrees
    against the subjects' own (24 ID scans), 2.2 (sd 1.5) OOD; the fitted tragions' and orbitales'
    -0.1 (sd 0.5, at most 1.3), 0.9 (sd 1.8)."""
    from ..generic import head_frame_from_landmarks

    generic = head.head_frame()[:3, :3]
    lm = head.points("landmarks")
    own = head_frame_from_landmarks({k: vertices[lm[k]] for k in ("t_l", "t_r", "or_l", "or_r")})[:3, :3]
    turn = np.degrees(np.arccos(np.clip((np.trace(own @ generic.T) - 1.0) / 2.0, -1.0, 1.0)))
    return own if turn <= max_deg else generic


def shape_evidence(scan, similarity: np.ndarray, base: np.ndarray, head, cfg: ShapeEvidenceConfig,
                   skip: tuple[str, ...] = ()) -> tuple[dict, list[Detection]]:
    """The geometric detections of a scan (a Mesh, scan frame) against a prior fit base (n, 3) (scan
    frame; similarity (4, 4) head -> scan): ({name: (3,) scan position} of those accepted and listed in
    cfg.landmarks, not in skip (the given points), every detection with its point in the head frame).
    Nothing with cfg.enabled false."""
    from ..mesh import apply_transform

    if not cfg.enabled:
        return {}, []
    lm = head.points("landmarks")
    Sinv = np.linalg.inv(similarity)
    prior = {n: apply_transform(Sinv, base[lm[n]][None])[0] for n in ("prn", "sn", "ls")}
    V = apply_transform(Sinv, scan.vertices)
    # only the face's front near the nose is searched: a 150k-vertex scan is cut to a few thousand first
    near = np.linalg.norm(V - prior["prn"], axis=1) < cfg.crop_mm
    V, faces = V[near], None
    if not scan.is_point_cloud and len(scan.faces):
        keep = near[scan.faces].all(1)
        remap = np.cumsum(near) - 1
        V, faces = densified(V, remap[scan.faces[keep]], cfg.max_edge_mm)
    dets = shape_features(V, faces, prior, cfg, fitted_frankfurt(apply_transform(Sinv, base), head, cfg.frankfurt_max_deg))
    used = {d.name: apply_transform(similarity, d.point[None])[0] for d in dets
            if d.accepted and d.name in cfg.landmarks and d.name not in skip}
    return used, dets


def combine(colour: dict, colour_dets: list[Detection], geometry: dict, geometry_dets: list[Detection]) -> tuple[dict, dict]:
    """({name: (3,)} one point per landmark, {name: "colour" | "geometry" | "colour+geometry"}) from the
    used colour and geometric points ({name: (3,)} each) and their detections: a landmark both found
    gets the mean of the two weighted by their confidences."""
    conf = {("colour", d.name): d.confidence for d in colour_dets}
    conf.update({("geometry", d.name): d.confidence for d in geometry_dets})
    points, sources = {}, {}
    for n in list(colour) + [n for n in geometry if n not in colour]:
        if n in colour and n in geometry:
            wc, wg = conf.get(("colour", n), 1.0), conf.get(("geometry", n), 1.0)
            points[n] = (wc * colour[n] + wg * geometry[n]) / max(wc + wg, 1e-9)
            sources[n] = "colour+geometry"
        else:
            points[n], sources[n] = (colour[n], "colour") if n in colour else (geometry[n], "geometry")
    return points, sources
