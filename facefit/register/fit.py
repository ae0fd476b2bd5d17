"""Fit the generic head to one scan (paper section 4): rigid normalisation, feature points, RBF warp,
local deformation. `fit_scan` is the Python API, `FitResult` its saved form (fit.ply, landmarks.json,
report.json, fit.npz).

method="paper": RBF warp from the feature points (Eq. 1-4), then every vertex to its closest scan point.
method="facefit" (default): a fit of the shape prior (register/shape_prior.py: the generic head plus the
span of MakeHuman's morph targets, with the similarity) to the scan and the given feature points; the
automatic feature points are read off it; the RBF warp (Eq. 1-4) from the prior fit's feature points to
the feature points; then the local deformation with binding (holes, distance, normals) and a harmonic
fill of the unbound vertices' displacements. Given points are pinned: the fit passes through them
(the RBF interpolates them, the local deformation and the fold-over repair keep them). With prior_enabled = false: the RBF warp from the
similarity, a Laplacian-regularised non-rigid refinement, then the local deformation.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import load_config
from ..errors import FacefitError
from ..mesh import Mesh, apply_transform, check_finite, face_normals, procrustes, vertex_normals
from .features import automatic_feature_points, check_on_surface, match_landmarks, model_points, \
    similarity_from_points
from .local import ScanSurface, affine_refine, bind_vertices, local_deform, nonrigid_refine, repair_foldovers, \
    unfold_triangles
from .rigid import decompose_similarity, icp_similarity, pose_score, rigid_align, sample_surface, face_template
from .warp import rbf_warp

METHODS = ("facefit", "paper")


@dataclass
class FitResult:
    """A fitted generic head. Arrays in the scan's frame, millimetres.

    vertices (n, 3); faces (m, 3) the generic head's; uv (n, 2) scan texture coordinates (NaN where
    unbound); bound (n,) bool; distance (n,) mm from the pre-projection position to the scan surface;
    scan_from_head (4, 4) similarity (generic head frame -> scan frame); head_frame_vertices (n, 3) mm,
    the fit rigidly (rotation + translation) normalised onto the generic head, for PCA;
    landmarks {name: (3,)} every model landmark in the scan frame; report dict."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    bound: np.ndarray
    distance: np.ndarray
    scan_from_head: np.ndarray
    head_frame_vertices: np.ndarray
    landmarks: dict = field(default_factory=dict)
    report: dict = field(default_factory=dict)

    @property
    def mesh(self) -> Mesh:
        uv = None if np.isnan(self.uv).all() else np.nan_to_num(self.uv, nan=0.0)
        return Mesh(self.vertices, self.faces, uv=uv)

    def save(self, out_dir: str | os.PathLike, units: str = "mm") -> Path:
        """Write fit.ply, landmarks.json, report.json and fit.npz into out_dir, in `units` (each atomically)."""
        from ..io import write_mesh
        from ..io.units import UNIT_SCALE_MM
        from ..pipeline.cache import atomic_path, atomic_write_json

        if units not in UNIT_SCALE_MM:
            raise FacefitError(f"unknown units '{units}': expected one of {', '.join(UNIT_SCALE_MM)}")
        k = 1.0 / UNIT_SCALE_MM[units]
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        S = np.diag([k, k, k, 1.0]) @ self.scan_from_head
        with atomic_path(out / "fit.npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, vertices=self.vertices * k, faces=self.faces, uv=self.uv, bound=self.bound,
                         distance=self.distance, scan_from_head=S, head_frame_vertices=self.head_frame_vertices,
                         units=np.array(units))
        write_mesh(out / "fit.ply", self.mesh, units=units)
        atomic_write_json(out / "landmarks.json", {
            "units": units, "landmarks": {n: (np.asarray(p) * k).tolist() for n, p in self.landmarks.items()}})
        atomic_write_json(out / "report.json", self.report)
        return out

    @classmethod
    def load(cls, out_dir: str | os.PathLike) -> "FitResult":
        """Read a saved fit back (arrays converted to mm)."""
        from ..io.units import UNIT_SCALE_MM

        out = Path(out_dir)
        if not (out / "fit.npz").is_file():
            raise FacefitError(f"{out} has no fit.npz: give a folder written by `facefit fit`")
        z = np.load(out / "fit.npz", allow_pickle=False)
        k = UNIT_SCALE_MM[str(z["units"])]
        lm = json.loads((out / "landmarks.json").read_text())
        report = json.loads((out / "report.json").read_text()) if (out / "report.json").is_file() else {}
        S = np.diag([k, k, k, 1.0]) @ z["scan_from_head"]
        return cls(z["vertices"] * k, z["faces"], z["uv"], z["bound"], z["distance"], S,
                   z["head_frame_vertices"], {n: np.asarray(p) * k for n, p in lm["landmarks"].items()}, report)


def _rigid_onto(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4x4 least-squares rigid transform (no scale) taking source (n, 3) onto target (n, 3)."""
    return procrustes(source, target)


def _one_point_per_vertex(points: dict, head) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(names, head vertex indices (k,), positions (k, 3)) of named points, keeping the first name of
    each vertex: two names may share a vertex, and the RBF needs distinct centres."""
    pts = model_points(head)
    names = list(points)
    _, first = np.unique([pts[n] for n in names], return_index=True)
    names = [names[i] for i in np.sort(first)]
    return names, np.array([pts[n] for n in names]), np.array([points[n] for n in names])


def _feature_checks(head, scan: Mesh, base: np.ndarray, S: np.ndarray, rc: dict) -> tuple[list[dict], dict]:
    """Features found on the scan against the prior fit base (n, 3) (scan frame, S head -> scan): the
    nose tip, lips' line and chin on the midline profile (register/profile.py). Returns (anchor sets
    to re-fit from, each {head vertex: (3,) scan-frame position} of the features off by more than
    profile_refit_mm, one set per lips'-line candidate off that far when the deepest is, each with the
    chin found below its candidate; report)."""
    from .profile import scan_profile_landmarks

    lm = head.points("landmarks")
    Sinv = np.linalg.inv(S)
    B = apply_transform(Sinv, base)
    model = {n: B[lm[n]] for n in ("n", "gn", "prn", "sto", "pg") if n in lm}
    found = scan_profile_landmarks(scan.vertices, None if scan.is_point_cloud else scan.faces, Sinv, model, rc)
    off = {n: float(np.linalg.norm(found[n] - model[n])) for n in ("prn", "sto", "pg") if n in found and n in model}
    wrong = sorted(n for n, d in off.items() if d > rc["profile_refit_mm"])
    rep = {"profile_offset_mm": {n: round(v, 2) for n, v in off.items()}, "tried": wrong}
    if not wrong:
        return [], rep
    on_scan = {n: apply_transform(S, found[n][None])[0] for n in wrong}
    sets = [{lm[n]: p for n, p in on_scan.items()}]
    if "sto" in wrong:
        # each other lips'-line candidate, with the chin found below it in place of the first's
        chins = found.get("pg_candidates") or [None] * len(found["sto_candidates"])
        for c, chin in zip(found["sto_candidates"][1:], chins[1:]):
            if np.linalg.norm(c - model["sto"]) <= rc["profile_refit_mm"]:
                continue
            other = {n: p for n, p in on_scan.items() if n != "pg"}
            other["sto"] = apply_transform(S, c[None])[0]
            if chin is not None and "pg" in model and np.linalg.norm(chin - model["pg"]) > rc["profile_refit_mm"]:
                other["pg"] = apply_transform(S, chin[None])[0]
            sets.append({lm[n]: p for n, p in other.items()})
    return sets, rep


def _feature_refit(prior, head, scan: Mesh, surface, base: np.ndarray, coefficients: np.ndarray, S: np.ndarray,
                   residual_mm: float, rc: dict, scan_points=None,
                   vertex_weight: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """The prior fit checked against features found on the scan (_feature_checks): where one is off, the
    prior is fitted again from there with those points as anchors (once per lips'-line candidate), and
    the re-fit closest to the scan replaces the first when its mean closest-point distance is not above
    the first's (residual_mm) by more than profile_accept_worse. Returns (base, coefficients, S,
    report; report["refit"] names the features of a kept re-fit)."""
    from .shape_prior import fit_shape_prior

    anchor_sets, rep = _feature_checks(head, scan, base, S, rc)
    rep["refit"] = []
    if not anchor_sets:
        return base, coefficients, S, rep
    fits = [fit_shape_prior(prior, head.faces, S, surface, rc, anchors=anchors, coefficients=coefficients,
                            first_round=rc["profile_refit_first_round"], anchor_weight=rc["profile_anchor_weight"],
                            scan_points=scan_points, vertex_weight=vertex_weight) for anchors in anchor_sets]
    after = [f[3]["rounds"][-1]["mean_mm"] for f in fits]
    k = int(np.argmin(after))
    rep.update(mean_mm_before=round(residual_mm, 4), mean_mm_after=round(after[k], 4))
    if len(fits) > 1:
        rep["candidates_mean_mm"] = [round(a, 4) for a in after]
    # a feature found on the scan can be wrong too (a lip that juts out past a small nose): the re-fit is
    # kept only when it fits the scan about as well or better
    if after[k] > residual_mm * (1.0 + rc["profile_accept_worse"]):
        return base, coefficients, S, rep
    rep["refit"] = rep["tried"]
    base2, coef2, S2, _ = fits[k]
    return base2, coef2, S2, rep


CRISP_LANDMARKS = ("en_l", "en_r", "ex_l", "ex_r", "prn", "sn", "ch_l", "ch_r", "ls", "li", "sto", "pg")


def _feature_sources(report: dict, given) -> dict:
    """{landmark: where its feature point came from} for the crisp landmarks: "file" (given), "colour"
    (the scan's image, register/evidence.py), "profile" (the midline profile's re-fit) or "prior"."""
    given_names = set(given[0]) if given is not None else set()
    colour = set((report.get("evidence") or {}).get("used", []))
    profile = {n for c in report.get("feature_checks", []) for n in c.get("refit", [])}
    return {n: "file" if n in given_names else "colour" if n in colour else "profile" if n in profile else "prior"
            for n in CRISP_LANDMARKS}


def _evidence_refit(prior, head, scan: Mesh, surface, base: np.ndarray, coefficients: np.ndarray, S: np.ndarray,
                    residual_mm: float, rc: dict, scan_points, vertex_weight: np.ndarray, cfg: dict, given,
                    given_anchors: dict | None):
    """The prior fit checked against the feature points the scan's colour image shows
    (register/evidence.py): the accepted detections (not given points) re-fit the prior as anchors,
    and the re-fit is kept when its mean closest-point distance is not above residual_mm by more than
    [register.evidence] accept_worse. Returns (base, coefficients, S, the detections used {name: (3,)
    scan frame}, report). The detections are used (they pin the RBF warp) whether or not the re-fit is kept."""
    from ..config import section
    from .evidence import detections_report, evidence_anchors
    from .evidence_config import EvidenceConfig
    from .shape_prior import fit_shape_prior

    ec = section(cfg, "register.evidence", EvidenceConfig)
    skip = tuple(given[0]) if given is not None else ()
    anchors, points, dets = evidence_anchors(scan, S, base, head, ec, skip, scene=surface.scene)
    rep = {"detections": detections_report(dets, points), "used": sorted(points), "refit": False}
    if not anchors:
        return base, coefficients, S, {}, rep
    # with given points the detections join them at the given points' weight; alone, they weigh as the
    # profile's points do
    both = {**anchors, **(given_anchors or {})}
    weight = ec.anchor_weight if given is None else rc["prior_anchor_weight"]
    V2, c2, S2, rep2 = fit_shape_prior(prior, head.faces, S, surface, rc, anchors=both, coefficients=coefficients,
                                       first_round=ec.refit_first_round, anchor_weight=weight, scan_points=scan_points,
                                       vertex_weight=vertex_weight)
    after = rep2["rounds"][-1]["mean_mm"] if rep2["rounds"] else float("inf")
    rep.update(mean_mm_before=round(residual_mm, 4), mean_mm_after=round(after, 4))
    if after > residual_mm * (1.0 + ec.accept_worse):
        # the span cannot bend to them without leaving the scan: the prior fit stays, and the points
        # still pin the warp (Eq. 1-3), which bends the face locally
        return base, coefficients, S, points, rep
    rep["refit"] = True
    return V2, c2, S2, points, rep


def large_piece_faces(scan: Mesh, cleanup_cfg: dict, cleanup_report: dict | None = None) -> np.ndarray | None:
    """(m,) bool: the faces of the scan's pieces of at least [cleanup] min_piece_area_fraction of the
    largest, or None when that is all of them (or a point cloud). The smaller pieces the cleanup keeps
    near the face (an ear seen apart) serve the fit; junk among them must not decide the scan's
    orientation or take the pose search's nose-tip candidates. cleanup_report: clean_scan's, whose
    near_pieces_kept = 0 spares the 50 ms of connected components."""
    fraction = cleanup_cfg.get("min_piece_area_fraction")
    if scan.is_point_cloud or not fraction or (cleanup_report or {}).get("near_pieces_kept", -1) == 0:
        return None
    from ..cleanup import small_piece_triangles

    small, _, _ = small_piece_triangles(scan.vertices, scan.faces, float(fraction))
    return ~small if small.any() else None


def prior_lambda_scale(generic_on_scan: np.ndarray, surface, rc: dict) -> float:
    """The factor on prior_lambdas for a scan that is both coarse and partial: (spacing /
    prior_coarse_spacing_mm)^2, at least 1, blended in as the share of the generic head (brought onto
    the scan by the rigid stage, (n, 3)) within prior_coverage_mm of the scan falls from
    prior_coverage_full to prior_coverage_partial. The ridge then grows with the scan's sample area:
    on a frontal 3 mm scan the loose last rounds let components that barely move the face throw the
    unseen crown and ears 10-40 mm off; a coarse all-round scan shows them and keeps its loose fit."""
    spacing = float(np.median(surface.spacing))
    coarse = max(1.0, (spacing / float(rc["prior_coarse_spacing_mm"])) ** 2)
    if coarse == 1.0:
        return 1.0
    near = surface.closest(generic_on_scan[::2])["distance"] < float(rc["prior_coverage_mm"])
    full, partial = float(rc["prior_coverage_full"]), float(rc["prior_coverage_partial"])
    share = float(np.clip((full - near.mean()) / max(full - partial, 1e-9), 0.0, 1.0))
    return 1.0 + (coarse - 1.0) * share


def count_foldovers(vertices: np.ndarray, faces: np.ndarray, reference_normals: np.ndarray) -> int:
    """Triangles (m,) of vertices (n, 3) whose normal points against reference_normals (m, 3)."""
    fn = face_normals(vertices, faces)
    return int(((fn * reference_normals).sum(1) < 0).sum())


def _face_vertex_mask(head, cfg: dict) -> np.ndarray:
    """(n,) bool: generic-head vertices of the inner face (the eyes, nose, mouth and chin regions,
    which every face scan shows), or of the rigid template's region without region annotations."""
    try:
        idx = np.concatenate([head.region(r) for r in ("eyes", "nose", "mouth", "chin")])
        mask = np.zeros(head.n_vertices, bool)
        mask[idx] = True
        return mask
    except FacefitError:
        pass
    v = head.vertices
    lo, hi = v.min(0), v.max(0)
    return (v[:, 2] > lo[2] + cfg["face_min_z_frac"] * (hi[2] - lo[2])) & \
           (v[:, 1] > lo[1] + cfg["face_min_y_frac"] * (hi[1] - lo[1]))


def _confidence(rc: dict, rigid_rep: dict, face_bound: float, face_resid: float, foldovers: int) -> dict:
    """A confidence in [0, 1] with the reasons that lowered it."""
    reasons = []
    c = 1.0
    if face_bound < rc["confidence_face_bound"]:
        c *= face_bound / rc["confidence_face_bound"]
        reasons.append(f"only {100 * face_bound:.0f}% of the face bound to the scan (partial scan, holes?)")
    if rigid_rep.get("score", 1.0) < rc["confidence_rigid_score"]:
        c *= rigid_rep["score"] / rc["confidence_rigid_score"]
        reasons.append(f"weak rigid alignment (score {rigid_rep['score']:.2f})")
    if rigid_rep.get("runner_up_score", 0.0) > rc["confidence_ambiguity"] * rigid_rep.get("score", 1.0):
        c *= 0.5
        reasons.append("another pose scored almost as well (ambiguous alignment)")
    if face_resid > rc["confidence_residual_mm"]:
        c *= rc["confidence_residual_mm"] / face_resid
        reasons.append(f"large residual before projection ({face_resid:.1f} mm)")
    if foldovers:
        c *= 0.5
        reasons.append(f"{foldovers} folded-over triangles")
    return {"value": round(float(np.clip(c, 0, 1)), 3),
            "level": "high" if c >= 0.75 else "medium" if c >= 0.4 else "low", "reasons": reasons}


def fit_scan(scan: Mesh, landmarks: dict | None = None, cfg: dict | None = None, method: str = "facefit",
             head=None, initial_similarity: np.ndarray | None = None) -> FitResult:
    """Fit the generic head to scan (a Mesh in mm, any pose). landmarks: {name: (3,)} any subset of the
    model's landmarks / feature points in the scan's frame (mm), or None for a fully automatic fit.

    initial_similarity: an optional 4x4 similarity scan_from_head (generic head frame -> scan frame, mm)
    that replaces the rigid normalisation (step 2). A debugging / benchmark hook (start from the true
    pose to measure the later steps alone), also useful for scans that are already aligned.

    An automatic fit from the pose search that binds under retry_face_bound of the inner face (or
    fails) is redone from the search's runner-up poses (_best_of_poses; report "pose_retry")."""
    from ..generic import load_generic_head

    times = {}
    t_all = t0 = time.perf_counter()
    if method not in METHODS:
        raise FacefitError(f"unknown fit method '{method}': expected one of {', '.join(METHODS)}")
    cfg = cfg or load_config()
    rc = cfg["register"]
    head = head or load_generic_head()
    if not isinstance(scan, Mesh):
        raise FacefitError(f"fit_scan needs a facefit Mesh, got {type(scan).__name__}: read it with facefit.io.read_scan")
    check_finite(scan.vertices, "scan")
    if scan.n_vertices < rc["min_scan_points"]:
        raise FacefitError(f"scan has only {scan.n_vertices} points: a face needs at least {rc['min_scan_points']}")
    report: dict = {"method": method, "scan_vertices": scan.n_vertices, "scan_faces": len(scan.faces)}

    if rc["cleanup"]:
        try:
            from ..cleanup import clean_scan
        except ImportError:
            clean_scan = None
        if clean_scan is not None:
            scan, clean_rep = clean_scan(scan, cfg.get("cleanup"))
            report["cleanup"] = clean_rep
            check_finite(scan.vertices, "cleaned scan")
    times["cleanup"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    large = large_piece_faces(scan, cfg.get("cleanup") or {}, report.get("cleanup"))
    surface = ScanSurface.build(scan, rc["bind_rim_spacings"], rc["normal_scale_mm"], winding_faces=large)
    times["surface"] = time.perf_counter() - t0

    # 2. rigid normalisation ----------------------------------------------------------
    t0 = time.perf_counter()
    given = None
    if landmarks:
        names, idx, pos, unknown = match_landmarks(landmarks, head)
        report["landmarks_unknown"] = unknown
        report["landmarks_used"] = names
        dist, keep = check_on_surface(names, pos, surface, rc["landmark_max_off_mm"], rc["landmark_max_far_fraction"])
        report["landmarks_dropped_off_surface"] = {n: round(float(d), 2) for n, d, k in zip(names, dist, keep) if not k}
        names = [n for n, k in zip(names, keep) if k]
        report["landmarks_used"] = names
        given = (names, idx[keep], pos[keep])
    if initial_similarity is not None:
        S = np.asarray(initial_similarity, np.float64)
        if S.shape != (4, 4) or not np.isfinite(S).all() or not np.allclose(S[3], [0, 0, 0, 1]):
            raise FacefitError("initial_similarity must be a finite 4x4 similarity matrix (last row 0 0 0 1)")
        s = decompose_similarity(S)[0]
        if not (rc["scale_min"] <= s <= rc["scale_max"]):
            raise FacefitError(f"initial_similarity scales the generic head by {s:.3g}: give it in mm "
                               f"(expected {rc['scale_min']}-{rc['scale_max']})")
        scan_ps = sample_surface(scan, rc["rigid_scan_points"], face_normal=surface.face_normal)
        tmpl = face_template(head, rc, rc["rigid_template_points"])
        rigid_rep = {"score": pose_score(tmpl, scan_ps, S, rc), "runner_up_score": 0.0, "scale": s,
                     "from_initial_similarity": True}
    elif given is not None and len(given[0]) >= 3:
        S = similarity_from_points(head.vertices[given[1]], given[2])
        s = decompose_similarity(S)[0]
        if not np.isfinite(S).all() or not (rc["scale_min"] <= s <= rc["scale_max"]):
            raise FacefitError(f"the landmarks imply a head {s:.2g} times the generic one: check their names, "
                               "sides (_l is the subject's left) and units")
        scan_ps = sample_surface(scan, rc["rigid_scan_points"], face_normal=surface.face_normal)
        tmpl = face_template(head, rc, rc["rigid_template_points"])
        S = icp_similarity(tmpl, scan_ps, S, rc["rigid_fine_iterations"] // 2, rc)
        rigid_rep = {"score": pose_score(tmpl, scan_ps, S, rc), "runner_up_score": 0.0,
                     "scale": decompose_similarity(S)[0], "from_landmarks": True}
    else:
        # the rigid search was tuned on the triangles' own normals: they are averaged only on dense scans
        rigid_n = None if scan.is_point_cloud else surface.outward_face_normals(rc["rigid_normal_scale_mm"])
        smooth_n = None if scan.is_point_cloud else surface.face_normal
        rigid_scan = scan
        if large is not None:  # the pose search sees the large pieces only (see large_piece_faces)
            rigid_scan, rigid_n, smooth_n = Mesh(scan.vertices, scan.faces[large]), rigid_n[large], smooth_n[large]
        try:
            S, rigid_rep = rigid_align(rigid_scan, head, rc, face_normal=rigid_n)
        except FacefitError:
            if smooth_n is None:
                raise
            # a noisy scan (0.5 mm along the normals on 1 mm triangles): its triangles' normals scatter by
            # 40 degrees and no pose scores like a face; the normals averaged over normal_scale_mm do
            S, rigid_rep = rigid_align(rigid_scan, head, rc, face_normal=smooth_n)
            rigid_rep["normals"] = f"averaged over {rc['normal_scale_mm']} mm (the scan's own did not align)"
    times["rigid"] = time.perf_counter() - t0
    fit = dict(scan=scan, surface=surface, given=given, cfg=cfg, head=head, method=method, t_all=t_all)
    others = rigid_rep.get("alternatives") if given is None and method == "facefit" else None
    if not others:
        return _fit_from_pose(S, rigid_rep, dict(report), dict(times), **fit)
    # an automatic fit from a searched pose: when it binds too little of the face (or fails), the
    # search's runner-up poses are tried too (see _best_of_poses)
    try:
        first = _fit_from_pose(S, rigid_rep, dict(report), dict(times), **fit)
        if first.report["face_bound_fraction"] >= rc["retry_face_bound"]:
            return first
    except FacefitError as e:
        first = e
    return _best_of_poses(first, others, rigid_rep, report, times, fit)


def _best_of_poses(first: FitResult | FacefitError, others: list[dict], rigid_rep: dict, report: dict,
                   times: dict, fit: dict) -> FitResult:
    """The fit binding the most of the face among the first (a FitResult, or the FacefitError it
    raised) and the fits from each of the rigid search's clearly different runner-up poses (others:
    [{"pose": 4x4 list, "score": inner-face score}]). On a one-sided scan the search can prefer a half
    turn whose fit binds next to nothing (or fails), while the right pose among the runners-up binds
    40 % of the face and more (186 half-face cuts: 6 of 7 failures mended)."""
    t0 = time.perf_counter()
    # index (0 the first pose, k the k-th alternative) -> its fit, where it did not fail
    fits = {} if isinstance(first, FacefitError) else {0: first}
    for k, alt in enumerate(others, 1):
        rep = {**rigid_rep, "score": alt["score"], "runner_up_score": rigid_rep["score"], "retried": True}
        try:
            fits[k] = _fit_from_pose(np.asarray(alt["pose"]), rep, dict(report), dict(times), **fit)
        except FacefitError:
            continue
    if not fits:
        raise first
    bound = [fits[k].report["face_bound_fraction"] if k in fits else None for k in range(len(others) + 1)]
    chosen = max(fits, key=lambda k: bound[k])
    best = fits[chosen]
    best.report["pose_retry"] = {"first_failed": str(first) if isinstance(first, FacefitError) else None,
                                 "face_bound_fractions": [None if b is None else round(b, 3) for b in bound],
                                 "chosen": chosen}
    best.report["seconds"]["pose_retry"] = round(time.perf_counter() - t0, 4)
    best.report["seconds"]["total"] = round(time.perf_counter() - fit["t_all"], 4)
    return best


def _fit_from_pose(S: np.ndarray, rigid_rep: dict, report: dict, times: dict, *, scan: Mesh, surface, given,
                   cfg: dict, head, method: str, t_all: float) -> FitResult:
    """Steps 3-5 of fit_scan and the fit's quality from the similarity S (4x4 scan_from_head) that step
    2 found; report and times: those of steps 1-2, completed here."""
    rc, rbf_cfg = cfg["register"], cfg.get("rbf", {})
    report["rigid"] = rigid_rep
    s, R, _ = decompose_similarity(S)
    G = apply_transform(S, head.vertices)
    ref_n = face_normals(head.vertices, head.faces) @ R.T  # the generic head's normals after the similarity

    # 3. feature points ---------------------------------------------------------------
    t0 = time.perf_counter()
    scan_samples = (sample_surface(scan, rc["symmetric_points"], seed=2, face_normal=surface.face_normal)
                    if rc["symmetric_weight"] > 0 else None)  # only the scan -> model term needs them
    anchors = None
    use_prior = method == "facefit" and rc["prior_enabled"]
    base = G  # the shape the RBF warp starts from
    if given is not None:
        fp_names, fp_idx, fp_pos = given
        anchors = dict(zip(fp_idx.tolist(), fp_pos))
        auto_fit = None
    if use_prior:
        # a fit inside the span of MakeHuman's targets: right along the surface, not only near it
        from .shape_prior import fit_shape_prior, load_shape_prior

        t1 = time.perf_counter()
        prior = load_shape_prior(head, rc)
        times["shape_prior_load"] = time.perf_counter() - t1
        prior_points = (sample_surface(scan, rc["prior_symmetric_points"], seed=3, face_normal=surface.face_normal)
                        if max(rc["prior_symmetric_weights"]) > 0 else None)
        # a coarse partial scan: stiffer rounds (see prior_lambda_scale); not with given points, which
        # hold the face themselves (20 coarse structured-light scans: dense face 0.77 -> 0.87 mm if so)
        lam_scale = prior_lambda_scale(G, surface, rc) if given is None else 1.0
        report["shape_prior_lambda_scale"] = round(lam_scale, 3)
        prior_rc = {**rc, "prior_lambdas": [lam_scale * float(v) for v in rc["prior_lambdas"]]}
        # the ears: thin and folded, their closest points bend the span's ear targets into fold-overs
        vw = np.ones(head.n_vertices)
        vw[np.concatenate([head.ear_vertices("l"), head.ear_vertices("r")])] = rc["prior_ear_weight"]
        base, coef, S, prior_rep = fit_shape_prior(prior, head.faces, S, surface, prior_rc, anchors=anchors,
                                                   scan_points=prior_points, vertex_weight=vw)
        report["shape_prior"] = prior_rep
        auto_fit = None
        prior_mm = prior_rep["rounds"][-1]["mean_mm"] if prior_rep["rounds"] else float("inf")
        if given is None:
            report["feature_checks"] = []
            for _ in range(rc["profile_passes"] if rc["profile_enabled"] else 0):
                base, coef, S, prof_rep = _feature_refit(prior, head, scan, surface, base, coef, S, prior_mm, prior_rc,
                                                         prior_points, vertex_weight=vw)
                report["feature_checks"].append(prof_rep)
                if not prof_rep["refit"]:
                    break  # the fit agrees with the profile (or the re-fit was no better)
                prior_mm = prof_rep["mean_mm_after"]
        base, coef, S, ev_points, report["evidence"] = _evidence_refit(
            prior, head, scan, surface, base, coef, S, prior_mm, prior_rc, prior_points, vw, cfg, given, anchors)
        if given is None:
            auto = automatic_feature_points(base, head, surface, R @ np.array([0.0, 0.0, 1.0]), rc)
            # the scan's own points where its colour showed them, in place of every name on their vertices
            pts = model_points(head)
            taken = {pts[n] for n in ev_points}
            auto = {n: p for n, p in auto.items() if pts[n] not in taken}
            auto.update(ev_points)
            fp_names, fp_idx, fp_pos = _one_point_per_vertex(auto, head)
        elif ev_points:
            pts = model_points(head)
            extra = {n: p for n, p in ev_points.items() if pts[n] not in set(fp_idx.tolist())}
            fp_names = list(fp_names) + list(extra)
            fp_idx = np.concatenate([fp_idx, np.array([pts[n] for n in extra], np.int64)])
            fp_pos = np.concatenate([fp_pos, np.array(list(extra.values())).reshape(-1, 3)])
    elif given is None:
        G0 = G
        if rc["affine_iterations"] > 0:
            G0, A = affine_refine(G, head.faces, surface, rc, rc["affine_iterations"])
            report["affine"] = A[:3, :3].round(4).tolist()
        auto_fit, nr_rep = nonrigid_refine(G0, head.faces, surface, rc, reference_normals=ref_n,
                                           scan_samples=scan_samples)
        report["automatic_fit"] = nr_rep
        auto = automatic_feature_points(auto_fit, head, surface, R @ np.array([0.0, 0.0, 1.0]), rc)
        fp_names, fp_idx, fp_pos = _one_point_per_vertex(auto, head)
    report["feature_points"] = {"source": "file" if given is not None else "automatic", "count": len(fp_names),
                                "sources": _feature_sources(report, given)}
    times["feature_points"] = time.perf_counter() - t0

    # 4. RBF warp (Eq. 1-4) -----------------------------------------------------------
    t0 = time.perf_counter()
    if len(fp_names) >= 4:
        src = base[fp_idx]
        sv = np.linalg.svd(src - src.mean(0), compute_uv=False)
        overrides = {}
        if sv[-1] < rc["affine_min_spread"] * sv[0]:
            # e.g. midline landmarks only: an affine part is undetermined across the plane; the
            # similarity already aligned the head, so the radial part alone carries the warp
            overrides["affine"] = False
            report["rbf_affine"] = "off: the feature points are (nearly) coplanar"
        W, _ = rbf_warp(base, src, fp_pos, rbf_cfg, names=fp_names, **overrides)
    else:
        W = base.copy()  # too few points for an affine RBF: the similarity is the warp
        report["rbf_skipped"] = f"only {len(fp_names)} feature points"
    times["rbf_warp"] = time.perf_counter() - t0

    # 5. local deformation ------------------------------------------------------------
    t0 = time.perf_counter()
    if method == "paper":
        c = surface.closest(W)
        V = c["point"]
        uv = c["uv"] if c["uv"] is not None else np.full((len(V), 2), np.nan)
        bound = np.ones(len(V), bool)
        distance = c["distance"]
    else:
        start = W if auto_fit is None else auto_fit
        if (not use_prior and (auto_fit is None or rc["refine_after_rbf"])) or (use_prior and rc["prior_refine"]):
            start, nr_rep = nonrigid_refine(W, head.faces, surface, rc, anchors=anchors, reference_normals=ref_n,
                                            scan_samples=scan_samples)
            report["refinement"] = nr_rep
        # the projection's fold-overs are re-filled against the prior fit where there is one: a harmonic
        # re-fill against the generic head would flatten the prior's creases over a whole patch
        fold_ref = base if use_prior else G
        out = local_deform(start, head.faces, surface, rc, reference_normals=face_normals(fold_ref, head.faces),
                           anchors=anchors)
        V, uv, bound, distance = out["vertices"], out["uv"], out["bound"], out["distance"]
        fixed = None if anchors is None else np.fromiter(anchors, np.int64)  # given points stay put
        V, touched = repair_foldovers(V, fold_ref, head.faces, rc["foldover_ring"], rc["foldover_passes"], fixed=fixed)
        # the prior's span and the projection both turn a few triangles in tight creases (eyelids,
        # mouth corners, nostrils, ear folds) against the generic head: slide their corners back
        # against the generic head brought onto the fit by its best similarity, as fold-overs are counted
        generic_on_fit = apply_transform(procrustes(head.vertices, V, scale=True), head.vertices)
        unfold = dict(area_fraction=rc["unfold_area_fraction"], max_passes=rc["unfold_max_passes"],
                      step_edges=rc["unfold_step_edges"], reach_edges=rc["unfold_reach_edges"])
        V, unfolded = unfold_triangles(V, generic_on_fit, head.faces, fixed=fixed, **unfold)
        if fixed is not None and count_foldovers(V, head.faces, face_normals(generic_on_fit, head.faces)):
            # a fold pinned by given points (between two mouth corners where the scan itself folds): they
            # slide a fraction of an edge, well inside a person's placement error
            pinned = V[fixed]
            V, again = unfold_triangles(V, generic_on_fit, head.faces, fixed=fixed,
                                        fixed_reach_edges=rc["unfold_given_reach_edges"], **unfold)
            unfolded |= again
            report["given_points_slid_mm"] = round(float(np.linalg.norm(V[fixed] - pinned, axis=1).max()), 3)
        if unfolded.any():  # the moved corners read the scan where they now are
            c = surface.closest(V[unfolded])
            distance[unfolded] = c["distance"]
            if c["uv"] is not None:
                uv[unfolded & bound] = c["uv"][bound[unfolded]]
        report["unfolded_vertices"] = int(unfolded.sum())
        bound &= ~touched
        uv[touched] = np.nan
        report["foldover_repaired_vertices"] = int(touched.sum())
    times["local_deformation"] = time.perf_counter() - t0

    # quality ---------------------------------------------------------------------------
    H = _rigid_onto(V, head.vertices)  # fit -> generic head; its inverse turn takes the head onto the fit
    # against the generic head after its best similarity onto the fit (the benchmark's definition)
    folds = count_foldovers(V, head.faces, face_normals(head.vertices, head.faces) @ H[:3, :3])
    face_mask = _face_vertex_mask(head, rc)
    face_bound = float(bound[face_mask].mean())
    resid = float(np.median(distance[face_mask & bound])) if (face_mask & bound).any() else float("inf")
    lm_idx = head.points("landmarks")
    lms = {n: V[i].copy() for n, i in lm_idx.items()}
    # a landmark whose vertex binds to the scan (near, normals agreeing) is measured; one the scan does
    # not show (under a cap, behind a frontal camera's view) is the model's prediction, less certain
    li = np.fromiter(lm_idx.values(), np.int64)
    near = bind_vertices(surface, V[li], vertex_normals(V, head.faces)[li], rc["landmark_observed_mm"],
                         rc["bind_normal_deg"])["bound"]
    seen = dict(zip(lm_idx, near.tolist()))
    report.update({
        "bound": int(bound.sum()), "vertices": len(V), "face_bound_fraction": face_bound,
        "residual_mm": {"median_face": resid, "mean_bound": float(distance[bound].mean()) if bound.any() else None,
                        "p95_bound": float(np.quantile(distance[bound], 0.95)) if bound.any() else None},
        "foldovers": folds, "scale": s,
        "landmarks_observed": [n for n in lm_idx if seen[n]], "landmarks_predicted": [n for n in lm_idx if not seen[n]],
        "confidence": _confidence(rc, rigid_rep, face_bound, resid, folds),
    })
    times["total"] = time.perf_counter() - t_all
    report["seconds"] = {k: round(v, 4) for k, v in times.items()}
    return FitResult(V, head.faces.copy(), uv, bound, distance, S, apply_transform(H, V), lms, report)
