"""Fit the generic head to one scan (paper section 4): `fit_scan` is the Python API and the
orchestrator, `FitResult` its saved form (fit.ply, landmarks.json, report.json, fit.npz).

The steps, each a function returning a small frozen result that the orchestrator reads its decisions
from (the report is assembled once from them at the end, output only):

    cleanup.clean             -> CleanedScan   (the cleaned mesh, its large pieces' faces)
    given_points              -> GivenPoints   (a user's landmarks matched to the model, off-surface ones dropped)
    rigid pose                -> RigidPose     (search, landmarks or initial similarity; runner-up poses)
    shape prior fit           -> PriorFit      (method facefit: the span of MakeHuman's targets + the similarity)
    profile check / re-fit    -> ProfileRefit  (automatic fits: nose tip, lips' line, chin on the midline)
    feature points            -> FeaturePoints (given, or read off the prior fit / the non-rigid fit);
                                 step 3 as a whole -> FeatureStep
    RBF warp (Eq. 1-4)        -> Warp
    local deformation         -> LocalFit      (binding, harmonic fill, fold-over repair, unfolding)
    quality                   -> Quality       (face bound fraction, residuals, fold-overs, confidence)

method="paper": the RBF warp from the feature points, then every vertex to its closest scan point.
method="facefit" (default): the shape prior fit to the scan (and the given points, which are pinned:
the RBF interpolates them, the local deformation and the unfolding keep them), the automatic feature
points read off it, the RBF warp, the local deformation. With [register.prior] enabled = false: an
affine ICP and a Laplacian-regularised refinement take the prior fit's place.
An automatic fit from the pose search that binds under [register] retry_face_bound of the inner face
(or fails) is redone from each of the search's runner-up poses; the one binding most wins.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..config import load_config
from ..errors import FacefitError
from ..mesh import (
    Mesh,
    apply_transform,
    check_finite,
    face_normals,
    grow_rings,
    procrustes,
    vertex_adjacency,
    vertex_normals,
)
from .config import (
    METHODS,
    EvidenceConfig,
    FitConfig,
    LocalConfig,
    PriorConfig,
    ProfileConfig,
    QualityConfig,
    RBFConfig,
    RigidConfig,
    ShapeEvidenceConfig,
    SurfaceConfig,
    UnfoldConfig,
    WarpConfig,
    fit_config,
)
from .features import automatic_feature_points, check_on_surface, match_landmarks, model_points
from .local import (
    ScanSurface,
    affine_refine,
    bind_vertices,
    hair_vertices,
    local_deform,
    nonrigid_refine,
    repair_and_unfold,
)
from .rigid import (
    RigidPose,
    decompose_similarity,
    face_template,
    icp_similarity,
    inner_face_vertices,
    pose_score,
    rigid_align,
    sample_surface,
)
from .shape_prior import PriorFit
from .warp import rbf_warp

if TYPE_CHECKING:
    from .hair import HairRows

__all__ = ["FitResult", "fit_scan", "METHODS"]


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


# -------------------------------------------------------------------------------------------
# the steps' results


@dataclass(frozen=True)
class GivenPoints:
    """A user's landmarks matched to the model: names (k,), head vertex indices (k,) int, scan-frame
    positions (k, 3) mm; unknown: names the model does not have; dropped_mm: {name: distance} of those
    dropped for lying off the scan surface."""

    names: tuple[str, ...]
    vertices: np.ndarray
    positions: np.ndarray
    unknown: tuple[str, ...]
    dropped_mm: dict

    def anchors(self) -> dict[int, np.ndarray]:
        """{head vertex: (3,) scan position}: the points the fit is pinned to."""
        return dict(zip(self.vertices.tolist(), self.positions))


@dataclass(frozen=True)
class ProfileCheck:
    """The features found on the scan's midline profile against a fit: offsets_mm {name: mm} of each
    feature found (prn, sto, pg), off the names off by more than refit_mm, anchor_sets one
    {head vertex: (3,) scan position} per set of points to re-fit from (one per lips'-line candidate)."""

    offsets_mm: dict
    off: tuple[str, ...]
    anchor_sets: tuple[dict, ...]


@dataclass(frozen=True)
class ProfileRefit:
    """One profile check and its re-fit: refit names the features of a kept re-fit (empty: the fit stays);
    mean_mm_before / after the fit's and the best re-fit's mean closest-point distances (None: no
    re-fit tried), candidates_mean_mm every re-fit's."""

    check: ProfileCheck
    refit: tuple[str, ...] = ()
    mean_mm_before: float | None = None
    mean_mm_after: float | None = None
    candidates_mean_mm: tuple[float, ...] = ()

    def report(self) -> dict:
        out = {"profile_offset_mm": {n: round(v, 2) for n, v in self.check.offsets_mm.items()},
               "tried": list(self.check.off), "refit": list(self.refit)}
        if self.mean_mm_before is not None:
            out.update(mean_mm_before=round(self.mean_mm_before, 4), mean_mm_after=round(self.mean_mm_after, 4))
        if len(self.candidates_mean_mm) > 1:
            out["candidates_mean_mm"] = [round(a, 4) for a in self.candidates_mean_mm]
        return out


@dataclass(frozen=True)
class FeaturePoints:
    """The feature points the warp runs from: names (k,), head vertex indices (k,) int, scan-frame
    positions (k, 3); source "file" (given) or "automatic"."""

    names: tuple[str, ...]
    vertices: np.ndarray
    positions: np.ndarray
    source: str


@dataclass(frozen=True)
class NonrigidFit:
    """The older path's automatic fit (no prior): vertices (n, 3), the affine ICP's 4x4 (or None) and
    the refinement's rounds (report, output)."""

    vertices: np.ndarray
    affine: np.ndarray | None
    report: dict


@dataclass(frozen=True)
class Warp:
    """The RBF warp's result: vertices (n, 3); affine whether it had its affine part; skipped whether
    there was no warp at all (too few points); note why (or why no affine part), None otherwise."""

    vertices: np.ndarray
    affine: bool
    note: str | None = None
    skipped: bool = False


@dataclass(frozen=True)
class LocalFit:
    """The local deformation's result: vertices (n, 3), uv (n, 2) (NaN where unbound), bound (n,) bool,
    distance (n,) mm; refinement the Laplacian refinement's rounds (or None); unfolded and
    foldover_repaired the vertices moved by each repair; given_slid_mm how far given points slid to
    undo a fold pinned by them (None: they did not)."""

    vertices: np.ndarray
    uv: np.ndarray
    bound: np.ndarray
    distance: np.ndarray
    refinement: dict | None = None
    unfolded: int = 0
    foldover_repaired: int = 0
    given_slid_mm: float | None = None
    hair: dict | None = None  # the hair and clothing test (local.hair_vertices): None when it did not run
    repaired: np.ndarray | None = None  # (n,) bool: the vertices the fold-over repair re-filled
    pins_released: tuple = ()  # the pinned vertices the repair re-filled: holding them folded (local.repair_and_unfold)


@dataclass(frozen=True)
class Quality:
    """The fit's quality: face_bound_fraction (inner-face vertices bound), visible_face_bound_fraction (of
    the visible face, visible_face_vertices, bound), median_face_mm (their median
    distance before projection), mean_bound_mm / p95_bound_mm over the bound vertices, foldovers
    (against the generic head after its best rigid motion onto the fit), observed / predicted
    landmarks, confidence {value, level, reasons, terms}; head_from_fit (4, 4) the rigid motion fit ->
    head; region_bound {eyes, nose, mouth: share bound}; profile_prn_mm the midline profile's nose tip
    against the prior fit's (None: not checked); evidence_mean the colour detections' mean confidence
    (None: no texture)."""

    face_bound_fraction: float
    median_face_mm: float
    mean_bound_mm: float | None
    p95_bound_mm: float | None
    foldovers: int
    observed: tuple[str, ...]
    predicted: tuple[str, ...]
    confidence: dict
    head_from_fit: np.ndarray
    region_bound: dict = field(default_factory=dict)
    profile_prn_mm: float | None = None
    evidence_mean: float | None = None
    visible_face_bound_fraction: float = 0.0  # the share of visible_face_vertices bound
    visible_face_vertices: int = 0
    scan_noise: dict | None = None  # scan_noise_report: the scan's own noise and the scan-to-fit median over the face


@dataclass(frozen=True)
class PoseFit:
    """Steps 3-5 and the quality from one rigid pose: what a fit from that pose is."""

    pose: RigidPose
    scan_from_head: np.ndarray
    prior: PriorFit | None
    profile: tuple[ProfileRefit, ...]
    nonrigid: NonrigidFit | None
    features: FeaturePoints
    warp: Warp
    local: LocalFit
    quality: Quality
    seconds: dict
    evidence: "EvidenceRefit | None" = None
    hair: dict | None = None  # the hair found after the prior's stiff rounds (HairRows.report), None: not looked for


@dataclass(frozen=True)
class PoseRetry:
    """The retry over the search's runner-up poses: first_failed the first fit's error (None: it bound
    too little), face_bound_fractions per pose (None: failed), chosen the index of the winner (0 the
    first pose), seconds the retry's time."""

    first_failed: str | None
    face_bound_fractions: tuple
    chosen: int
    seconds: float


# -------------------------------------------------------------------------------------------
# the steps


def _one_point_per_vertex(points: dict, head) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(names, head vertex indices (k,), positions (k, 3)) of named points, keeping the first name of
    each vertex: two names may share a vertex, and the RBF needs distinct centres."""
    pts = model_points(head)
    names = list(points)
    _, first = np.unique([pts[n] for n in names], return_index=True)
    names = [names[i] for i in np.sort(first)]
    return names, np.array([pts[n] for n in names]), np.array([points[n] for n in names])


def given_points(landmarks: dict, head, surface: ScanSurface, cfg) -> GivenPoints:
    """A user's landmarks {name: (3,)} matched to the model's points, those farther than
    cfg.landmark_max_off_mm ([register]) from the scan surface dropped (too many: FacefitError)."""
    names, idx, pos, unknown = match_landmarks(landmarks, head)
    dist, keep = check_on_surface(names, pos, surface, cfg.landmark_max_off_mm, cfg.landmark_max_far_fraction)
    dropped = {n: round(float(d), 2) for n, d, k in zip(names, dist, keep) if not k}
    return GivenPoints(tuple(n for n, k in zip(names, keep) if k), idx[keep], pos[keep], tuple(unknown), dropped)


def check_scale(S: np.ndarray, cfg: RigidConfig, what: str, fix: str) -> None:
    """FacefitError unless the similarity S (4, 4) is finite and scales the generic head within
    cfg.scale_min .. scale_max; the message is "{what} {scale} times the generic one: {fix}"."""
    s = decompose_similarity(S)[0]
    if not np.isfinite(S).all() or not (cfg.scale_min <= s <= cfg.scale_max):
        raise FacefitError(f"{what} {s:.3g} times the generic one (expected {cfg.scale_min}-{cfg.scale_max}): {fix}")


def pose_from_similarity(scan: Mesh, surface: ScanSurface, head, S: np.ndarray, cfg: RigidConfig,
                         source: str, iterations: int = 0) -> RigidPose:
    """The RigidPose of a similarity S (4, 4) scan_from_head given from outside (source "initial") or
    from given landmarks (source "landmarks"), after `iterations` of the face template's ICP."""
    scan_ps = sample_surface(scan, cfg.scan_points, face_normal=surface.face_normal)
    tmpl = face_template(head, cfg, cfg.template_points)
    if iterations:
        S = icp_similarity(tmpl, scan_ps, S, iterations, cfg, cfg.trim)
    return RigidPose(S, pose_score(tmpl, scan_ps, S, cfg), 0.0, source)


def search_pose(scan: Mesh, surface: ScanSurface, head, large_faces: np.ndarray | None, cfg: RigidConfig,
                surface_cfg: SurfaceConfig) -> RigidPose:
    """The pose search (rigid.rigid_align) on the scan's large pieces. It was tuned on the triangles'
    own normals: they are averaged (over rigid_normal_scale_mm) only on dense scans; when no pose
    scores like a face with them (a noisy scan: its triangles' normals scatter by 40 degrees), the
    surface's normals (averaged over normal_scale_mm) are tried."""
    rigid_n = None if scan.is_point_cloud else surface.outward_face_normals(surface_cfg.rigid_normal_scale_mm)
    smooth_n = None if scan.is_point_cloud else surface.face_normal
    rigid_scan = scan
    if large_faces is not None:  # small pieces kept near the face must not take the nose-tip candidates
        rigid_scan, rigid_n, smooth_n = Mesh(scan.vertices, scan.faces[large_faces]), rigid_n[large_faces], \
            smooth_n[large_faces]
    # projected_sampling: the triangles' areas projected on the averaged normals, so that rough hair's
    # crumpled triangles take fewer of the face's samples (rigid.sample_surface; off: see default.toml)
    area_n = smooth_n if cfg.projected_sampling else None
    try:
        return rigid_align(rigid_scan, head, cfg, face_normal=rigid_n, area_normal=area_n)
    except FacefitError:
        if smooth_n is None:
            raise
        pose = rigid_align(rigid_scan, head, cfg, face_normal=smooth_n, area_normal=area_n)
        note = f"averaged over {surface_cfg.normal_scale_mm} mm (the scan's own did not align)"
        return dataclasses.replace(pose, search={**pose.search, "normals": note})


def prior_lambda_scale(generic_on_scan: np.ndarray, surface, cfg: PriorConfig) -> float:
    """The factor on [register.prior] lambdas for a scan that is both coarse and partial: (spacing /
    coarse_spacing_mm)^2, at least 1, blended in as the share of the generic head (brought onto the
    scan by the rigid stage, (n, 3)) within coverage_mm of the scan falls from coverage_full to
    coverage_partial. The ridge then grows with the scan's sample area: on a frontal 3 mm scan the
    loose last rounds let components that barely move the face throw the unseen crown and ears 10-40 mm
    off; a coarse all-round scan shows them and keeps its loose fit."""
    spacing = float(np.median(surface.spacing))
    coarse = max(1.0, (spacing / float(cfg.coarse_spacing_mm)) ** 2)
    if coarse == 1.0:
        return 1.0
    near = surface.closest(generic_on_scan[::2])["distance"] < float(cfg.coverage_mm)
    full, partial = float(cfg.coverage_full), float(cfg.coverage_partial)
    share = float(np.clip((full - near.mean()) / max(full - partial, 1e-9), 0.0, 1.0))
    return 1.0 + (coarse - 1.0) * share


def fit_prior(prior, head, surface: ScanSurface, S: np.ndarray, cfg: PriorConfig, bind_normal_deg: float,
              lambda_scale: float, anchors: dict | None, scan_points, vertex_weight: np.ndarray,
              coefficients: np.ndarray | None = None, first_round: int = 0,
              anchor_weight: float | None = None, bounds=None) -> PriorFit:
    """shape_prior.fit_shape_prior of the generic head's faces (arguments as there; bounds: an earlier
    fit's PriorFit.bounds on this surface)."""
    from .shape_prior import fit_shape_prior

    return fit_shape_prior(prior, head.faces, S, surface, cfg, bind_normal_deg, anchors=anchors,
                           vertex_weight=vertex_weight, coefficients=coefficients, first_round=first_round,
                           anchor_weight=anchor_weight, scan_points=scan_points, lambda_scale=lambda_scale,
                           bounds=bounds)


def points_away_from(points, vertices: np.ndarray, mask: np.ndarray):
    """The scan samples (a rigid.PointSet, or None) whose nearest of vertices (n, 3) is not in mask (n,)
    bool: the scan -> model rows of hair would pull the scalp out to it as the model -> scan rows do."""
    from scipy.spatial import cKDTree

    from .rigid import PointSet

    if points is None or not mask.any():
        return points
    _, j = cKDTree(vertices).query(points.points)
    keep = ~mask[j]
    return PointSet(points.points[keep], points.normals[keep])


def prior_under_hair(prior, head, surface: ScanSurface, S: np.ndarray, fc: FitConfig, bind_normal_deg: float,
                     lambda_scale: float, anchors: dict | None, scan_points, vertex_weight: np.ndarray):
    """The first shape prior fit, with hair kept out of it ([register.hair]): the hair is found
    (hair.find_hair: colour, roughness) on the generic head at the rigid pose S (detect_round 0) or on a
    fit of the prior's first detect_round (stiff) rounds, and the prior is then fitted from the rigid pose
    with the hair vertices' rows at prior_weight and without the scan samples nearest them. (From the
    rigid pose, not on from the stiff rounds: those already grew the skull and its scale to the hair,
    and the later rounds keep that scale.) Returns (PriorFit, the vertex weights (n,) and scan samples
    the later fits use, HairRows or None)."""
    hc = fc.hair
    p = fc.prior
    if hc is None or not hc.enabled or not (0 <= int(hc.detect_round) < len(p.lambdas)):
        fit = fit_prior(prior, head, surface, S, p, bind_normal_deg, lambda_scale, anchors, scan_points, vertex_weight)
        return fit, vertex_weight, scan_points, None
    from .hair import find_hair

    k = int(hc.detect_round)
    if k == 0:
        probe = apply_transform(S, head.vertices)
    else:
        stiff_cfg = dataclasses.replace(p, lambdas=tuple(p.lambdas[:k]), max_mm=tuple(p.max_mm[:k]),
                                        symmetric_weights=tuple(p.symmetric_weights[:k]))
        stiff = fit_prior(prior, head, surface, S, stiff_cfg, bind_normal_deg, lambda_scale, anchors, scan_points,
                          vertex_weight)
        probe = stiff.vertices
    hair = find_hair(probe, head.faces, surface, head, hc, fc.texture, tree=surface.vertex_tree())
    factor = hair.weights(hc.prior_weight, hc.colour_prior_weight, hc.rough_share)
    if (factor == 1.0).all():  # nothing to keep out: the fit goes on from the stiff rounds (the one-piece fit)
        if k == 0:
            fit = fit_prior(prior, head, surface, S, p, bind_normal_deg, lambda_scale, anchors, scan_points,
                            vertex_weight)
        else:
            fit = fit_prior(prior, head, surface, stiff.similarity, p, bind_normal_deg, lambda_scale, anchors,
                            scan_points, vertex_weight, coefficients=stiff.coefficients, first_round=k,
                            bounds=stiff.bounds)
            fit = dataclasses.replace(fit, report={**fit.report, "rounds": stiff.report["rounds"] + fit.report["rounds"]})
        return fit, vertex_weight, scan_points, hair
    vw = vertex_weight * factor
    pts = points_away_from(scan_points, probe, factor < 1.0)
    fit = fit_prior(prior, head, surface, S, p, bind_normal_deg, lambda_scale, anchors, pts, vw,
                    bounds=None if k == 0 else stiff.bounds)
    return fit, vw, pts, hair


def profile_check(head, scan: Mesh, base: np.ndarray, S: np.ndarray, cfg: ProfileConfig) -> ProfileCheck:
    """Features found on the scan against the prior fit base (n, 3) (scan frame, S head -> scan): the
    nose tip, lips' line and chin on the midline profile (register/profile.py). The anchor sets re-fit
    the features off by more than refit_mm, one set per lips'-line candidate off that far when the
    deepest is, each with the chin found below its candidate."""
    from .profile import scan_profile_landmarks

    lm = head.points("landmarks")
    Sinv = np.linalg.inv(S)
    B = apply_transform(Sinv, base)
    model = {n: B[lm[n]] for n in ("n", "gn", "prn", "sto", "pg") if n in lm}
    found = scan_profile_landmarks(scan.vertices, None if scan.is_point_cloud else scan.faces, Sinv, model, cfg)
    off = {n: float(np.linalg.norm(found[n] - model[n])) for n in ("prn", "sto", "pg") if n in found and n in model}
    wrong = tuple(sorted(n for n, d in off.items() if d > cfg.refit_mm))
    if not wrong:
        return ProfileCheck(off, wrong, ())
    on_scan = {n: apply_transform(S, found[n][None])[0] for n in wrong}
    sets = [{lm[n]: p for n, p in on_scan.items()}]
    if "sto" in wrong:
        # each other lips'-line candidate, with the chin found below it in place of the first's
        chins = found.get("pg_candidates") or [None] * len(found["sto_candidates"])
        for c, chin in zip(found["sto_candidates"][1:], chins[1:]):
            if np.linalg.norm(c - model["sto"]) <= cfg.refit_mm:
                continue
            other = {n: p for n, p in on_scan.items() if n != "pg"}
            other["sto"] = apply_transform(S, c[None])[0]
            if chin is not None and "pg" in model and np.linalg.norm(chin - model["pg"]) > cfg.refit_mm:
                other["pg"] = apply_transform(S, chin[None])[0]
            sets.append({lm[n]: p for n, p in other.items()})
    return ProfileCheck(off, wrong, tuple(sets))


def profile_refit(prior, head, scan: Mesh, surface: ScanSurface, fit: PriorFit, cfg: ProfileConfig,
                  prior_cfg: PriorConfig, bind_normal_deg: float, scan_points,
                  vertex_weight: np.ndarray) -> tuple[PriorFit, ProfileRefit]:
    """The prior fit checked against features found on the scan (profile_check): where one is off, the
    prior is fitted again from there with those points as anchors (once per lips'-line candidate), and
    the re-fit closest to the scan replaces the fit when its mean closest-point distance is not above
    the fit's by more than cfg.accept_worse. Returns (the fit kept, the check and re-fit)."""
    pc = cfg
    check = profile_check(head, scan, fit.vertices, fit.similarity, pc)
    if not check.anchor_sets:
        return fit, ProfileRefit(check)
    fits = [fit_prior(prior, head, surface, fit.similarity, prior_cfg, bind_normal_deg, fit.lambda_scale, anchors,
                      scan_points, vertex_weight, coefficients=fit.coefficients, first_round=pc.refit_first_round,
                      anchor_weight=pc.anchor_weight, bounds=fit.bounds)
            for anchors in check.anchor_sets]
    after = [f.mean_mm for f in fits]
    k = int(np.argmin(after))
    # a feature found on the scan can be wrong too (a lip that juts out past a small nose): the re-fit is
    # kept only when it fits the scan about as well or better
    better = after[k] <= fit.mean_mm * (1.0 + pc.accept_worse)
    result = ProfileRefit(check, check.off if better else (), fit.mean_mm, after[k], tuple(after))
    if not better:
        return fit, result
    # the re-fit's coefficients and similarity continue; its report stays the first fit's
    return dataclasses.replace(fits[k], report=fit.report, mean_mm=after[k]), result


@dataclass(frozen=True)
class EvidenceRefit:
    """The feature points the scan's colour image shows, against a prior fit (register/evidence.py):
    detections (every evidence.Detection), used {name: (3,) scan position} those that shaped the fit
    (accepted, in [register.evidence] landmarks, not given: anchors of a kept re-fit, or pinned in the
    warp), refit whether the prior re-fit with them as anchors was kept, mean_mm_before / after the
    fit's and the re-fit's mean closest-point distances, pinned whether they pin the warp,
    unpinned_repaired the vertices the fold-over repair re-filled when they did and the fit was redone
    without them, or without those near the extra re-filled patch ([register.evidence] max_repaired_vertices:
    more than that many beyond the fit without them; unpinned {name: why} says which)."""

    detections: tuple
    used: dict
    refit: bool = False
    mean_mm_before: float | None = None
    mean_mm_after: float | None = None
    pinned: bool = False
    unpinned_repaired: int | None = None
    geometry: tuple = ()  # the geometric detections (shape_evidence.py), apart: the confidence reads the colour ones
    sources: dict | None = None  # {name: "colour", "geometry" or "colour+geometry"} of used (None: all colour)
    unpinned: dict | None = None  # {name: why} the points no longer pinning the warp (their pinning folded)
    released: tuple = ()  # pinned points the fold repair re-filled, since holding them folded (still pinning the warp)

    def source(self, name: str) -> str:
        return (self.sources or {}).get(name, "colour")

    def report(self) -> dict:
        from .evidence import detections_report

        out = {"detections": detections_report(list(self.detections), self.used), "used": sorted(self.used),
               "refit": self.refit, "pinned": self.pinned}
        if self.geometry:
            out["geometry_detections"] = detections_report(list(self.geometry), self.used)
            out["sources"] = {n: self.source(n) for n in sorted(self.used)}
        if self.unpinned_repaired is not None:
            which = "them" if not self.pinned else "the points near the extra re-filled patch"
            out["unpinned"] = (f"pinned, the fold-over repair re-filled {self.unpinned_repaired} vertices: "
                               f"fitted again without pinning {which}")
        if self.unpinned:
            out["unpinned_points"] = dict(self.unpinned)
        if self.released:
            out["released_by_repair"] = {n: ("holding it through the fold repair left a fold or grew the re-filled patch: "
                                             "re-filled as any vertex, still pinning the warp")
                                         for n in self.released}
        if self.mean_mm_before is not None:
            out.update(mean_mm_before=round(self.mean_mm_before, 4), mean_mm_after=round(self.mean_mm_after, 4))
        return out


def evidence_refit(prior, head, scan: Mesh, surface: ScanSurface, fit: PriorFit, given: GivenPoints | None,
                   cfg: EvidenceConfig, prior_cfg: PriorConfig, bind_normal_deg: float, scan_points,
                   vertex_weight: np.ndarray, shape_cfg: ShapeEvidenceConfig | None = None) -> tuple[PriorFit, EvidenceRefit]:
    """The prior fit checked against the feature points the scan's colour image shows: the accepted
    detections (not the given points) re-fit the prior as anchors (with the given points, at their
    weight; alone, at cfg.anchor_weight), and the re-fit is kept when its mean closest-point distance is
    not above the fit's by more than cfg.accept_worse. The detections pin the warp either way: where the
    span cannot bend to them without leaving the scan, the RBF warp (Eq. 1-3) bends the face locally.
    With shape_cfg, the scan's geometric detections (shape_evidence.py) join them (a landmark found by
    both: their mean weighted by confidence)."""
    from .evidence import evidence_anchors

    skip = tuple(given.names) if given is not None else ()
    geometry = None
    if shape_cfg is not None and shape_cfg.enabled:
        from ..threads import in_thread
        from .shape_evidence import shape_evidence

        # the scan's geometry beside its colour (each reads only the fit): on two cores
        geometry = in_thread(shape_evidence, scan, fit.similarity, fit.vertices, head, shape_cfg, skip)
    anchors, points, dets = evidence_anchors(scan, fit.similarity, fit.vertices, head, cfg, skip, scene=surface.scene)
    gdets, sources = [], None
    if geometry is not None:
        from .shape_evidence import combine

        geometric, gdets = geometry.result()
        points, sources = combine(points, dets, geometric, gdets)
        lm = head.points("landmarks")
        anchors = {lm[n]: p for n, p in points.items()}
    if not anchors:
        return fit, EvidenceRefit(tuple(dets), {}, geometry=tuple(gdets))
    both = {**anchors, **(given.anchors() if given is not None else {})}
    weight = cfg.anchor_weight if given is None else prior_cfg.anchor_weight
    new = fit_prior(prior, head, surface, fit.similarity, prior_cfg, bind_normal_deg, fit.lambda_scale, both,
                    scan_points, vertex_weight, coefficients=fit.coefficients, first_round=cfg.refit_first_round,
                    anchor_weight=weight, bounds=fit.bounds)
    keep = new.mean_mm <= fit.mean_mm * (1.0 + cfg.accept_worse)
    # without pin_warp the points act through a kept re-fit only (the features are then read off it)
    used = points if cfg.pin_warp or keep else {}
    result = EvidenceRefit(tuple(dets), used, keep, fit.mean_mm, new.mean_mm, pinned=cfg.pin_warp,
                           geometry=tuple(gdets), sources=sources)
    return (dataclasses.replace(new, report=fit.report) if keep else fit), result


def with_evidence(features: FeaturePoints, used: dict, head) -> FeaturePoints:
    """The feature points with the scan's own points (used {name: (3,)}) in place of every point on
    their vertices (a feature point may share a landmark's vertex), or added after given points."""
    if not used:
        return features
    pts = model_points(head)
    taken = {pts[n] for n in used}
    if features.source == "file":
        extra = {n: p for n, p in used.items() if pts[n] not in set(features.vertices.tolist())}
        return FeaturePoints(tuple(features.names) + tuple(extra),
                             np.concatenate([features.vertices, np.array([pts[n] for n in extra], np.int64)]),
                             np.concatenate([features.positions, np.array(list(extra.values())).reshape(-1, 3)]),
                             features.source)
    keep = [i for i, v in enumerate(features.vertices.tolist()) if v not in taken]
    return FeaturePoints(tuple(features.names[i] for i in keep) + tuple(used),
                         np.concatenate([features.vertices[keep], np.array([pts[n] for n in used], np.int64)]),
                         np.concatenate([features.positions[keep], np.array(list(used.values()))]), features.source)


def warp_to_points(base: np.ndarray, features: FeaturePoints, cfg: WarpConfig, rbf_cfg: RBFConfig) -> Warp:
    """The RBF warp (Eq. 1-4) of base (n, 3) taking its feature-point vertices onto the feature points;
    without the affine part when the points are (nearly) coplanar (e.g. midline landmarks only: an
    affine part is undetermined across the plane; the similarity already aligned the head, so the
    radial part alone carries the warp); no warp with fewer than cfg.min_points."""
    if len(features.names) < cfg.min_points:
        return Warp(base.copy(), False, f"only {len(features.names)} feature points", skipped=True)
    src = base[features.vertices]
    sv = np.linalg.svd(src - src.mean(0), compute_uv=False)
    flat = bool(sv[-1] < cfg.affine_min_spread * sv[0])
    W, _ = rbf_warp(base, src, features.positions, rbf_cfg, names=list(features.names), affine=False if flat else None)
    return Warp(W, rbf_cfg.affine and not flat, "off: the feature points are (nearly) coplanar" if flat else None)


def count_foldovers(vertices: np.ndarray, faces: np.ndarray, reference_normals: np.ndarray) -> int:
    """Triangles (m,) of vertices (n, 3) whose normal points against reference_normals (m, 3)."""
    fn = face_normals(vertices, faces)
    return int(((fn * reference_normals).sum(1) < 0).sum())


def local_fit(start: np.ndarray, fold_ref: np.ndarray, head, surface: ScanSurface, anchors: dict | None,
              cfg: LocalConfig, unfold_cfg: UnfoldConfig, bind_normal_deg: float, texture_cfg=None,
              hair_rows: np.ndarray | None = None, pins: dict | None = None, pin_rings: int = 2) -> LocalFit:
    """Step 5 from start (n, 3): every vertex to its closest scan point where it binds (the rest by a
    harmonic fill), triangles flipped against fold_ref (n, 3) re-filled against it (the prior fit where
    there is one: a re-fill against the generic head would flatten the prior's creases over a whole
    patch), then the remaining folds unfolded against the generic head brought onto the fit by its best
    similarity (as fold-overs are counted). Given points (anchors) stay put; where a fold is pinned by
    them (between two mouth corners where the scan itself folds) they slide a fraction of an edge.
    With [register.local] hair_from_colour and a textured scan, the vertices the first projection put
    on hair or clothing (local.hair_vertices, texture_cfg the [texture] section's test) are projected
    again unbound: the scalp under hair keeps the prior's shape. hair_rows (n,) bool: vertices found on
    hair before the prior's later rounds ([register.hair] unbind), never bound. pins {vertex: (3,) scan
    point}: the vertices the warp pinned to the scan's feature points, held there by the fold repair and
    the unfolding as given points are, except those whose holding leaves a fold, or grows the re-filled
    patch, within pin_rings rings (local.repair_and_unfold: those are re-filled, LocalFit.pins_released)."""
    faces = head.faces
    ref_n = face_normals(fold_ref, faces)
    out = local_deform(start, faces, surface, cfg, bind_normal_deg, reference_normals=ref_n, anchors=anchors,
                       exclude=hair_rows)
    hair = None
    scan = surface.mesh
    if cfg.hair_from_colour and texture_cfg is not None and scan.texture is not None and scan.uv is not None:
        try:
            removed, hair = hair_vertices(out["vertices"], faces, out["uv"], out["bound"], scan.texture, texture_cfg, head)
        except FacefitError as e:  # no skin to compare with (the forehead and cheeks unbound): keep the binding
            removed, hair = None, {"unbound": 0, "skipped": str(e)}
        if removed is not None and removed.any():
            out = local_deform(start, faces, surface, cfg, bind_normal_deg, reference_normals=ref_n, anchors=anchors,
                               exclude=removed if hair_rows is None else removed | hair_rows)
    V, uv, bound, distance = out["vertices"], out["uv"], out["bound"], out["distance"]
    given_idx = None if anchors is None else np.fromiter(anchors, np.int64)
    u = unfold_cfg
    unfold = dict(area_fraction=u.area_fraction, max_passes=u.max_passes, step_edges=u.step_edges,
                  reach_edges=u.reach_edges)
    r = repair_and_unfold(V, fold_ref, head.vertices, faces, cfg.foldover_rings, cfg.foldover_passes, unfold,
                          u.given_reach_edges, fixed=given_idx, held=pins, release_rings=pin_rings)
    V, touched, unfolded, slid, released = r.vertices, r.touched, r.unfolded, r.given_slid_mm, r.released
    if unfolded.any():  # the moved corners read the scan where they now are
        c = surface.closest(V[unfolded])
        distance[unfolded] = c["distance"]
        if c["uv"] is not None:
            uv[unfolded & bound] = c["uv"][bound[unfolded]]
    bound &= ~touched
    uv[touched] = np.nan
    return LocalFit(V, uv, bound, distance, None, int(unfolded.sum()), int(touched.sum()), slid, hair, touched,
                    tuple(int(i) for i in released))


def face_vertex_mask(head, cfg: RigidConfig) -> np.ndarray:
    """(n,) bool: the inner face (rigid.inner_face_vertices), or without region annotations the face
    template's part of the head (in front of face_min_z_frac of its depth, above face_min_y_frac)."""
    mask = inner_face_vertices(head)
    if mask is not None:
        return mask
    v = head.vertices
    lo, hi = v.min(0), v.max(0)
    return (v[:, 2] > lo[2] + cfg.face_min_z_frac * (hi[2] - lo[2])) & \
           (v[:, 1] > lo[1] + cfg.face_min_y_frac * (hi[1] - lo[1]))


def visible_from_front(vertices: np.ndarray, faces: np.ndarray, which: np.ndarray, tol_mm: float = 0.5) -> np.ndarray:
    """(k,) bool: of the vertices (n, 3) (a frame with z forward) indexed by which (k,), those that a ray
    from the front (along -z) reaches first: without the eyeballs' hidden parts, the inside of the lips
    and the nostrils, which no scanner shows."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32))
    P = vertices[which]
    z0 = float(vertices[:, 2].max()) + 10.0
    rays = np.zeros((len(P), 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = P[:, 0], P[:, 1], z0, -1.0
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.abs(t - (z0 - P[:, 2])) < tol_mm


def visible_face_vertices(vertices: np.ndarray, head, surface: ScanSurface, head_from_fit: np.ndarray,
                          rigid_cfg: RigidConfig) -> np.ndarray:
    """(n,) bool: THE visible face (report.json visible_face_bound_fraction, tools/bench_ood.py): the
    inner-face vertices of the fit (n, 3) that a ray from the front of the fit, brought onto the generic
    head by head_from_fit (4, 4), reaches first, whose closest scan point lies within the scan's extent
    (not beside a rim or over a hole) and faces the fit (the scan's normal within 90 degrees of the
    vertex's). What a scanner could show and this scan does: the share of it bound is the binding's
    own figure, free of the eyeballs' backs, the mouth's inside and the parts the scan did not cover."""
    inner = np.nonzero(face_vertex_mask(head, rigid_cfg))[0]
    front = inner[visible_from_front(apply_transform(head_from_fit, vertices), head.faces, inner)]
    c = surface.closest(vertices[front])
    facing = (c["normal"] * vertex_normals(vertices, head.faces)[front]).sum(1) > 0
    out = np.zeros(len(vertices), bool)
    out[front[~c["border"] & facing]] = True
    return out


FACE_REGIONS = ("eyes", "nose", "mouth")  # a face shows each of them, at least in part


def region_bound(bound: np.ndarray, head) -> dict:
    """{region: share of its generic-head vertices bound} for FACE_REGIONS (bound (n,) bool); {} when
    the head has no region annotations."""
    try:
        return {r: float(bound[head.region(r)].mean()) for r in FACE_REGIONS}
    except FacefitError:
        return {}


def _ramp(x: float, zero: float, full: float) -> float:
    """0 at zero, 1 at full, linear between (either order), clipped."""
    return float(np.clip((x - zero) / (full - zero), 0.0, 1.0)) if full != zero else float(x >= full)


def confidence(cfg: QualityConfig, pose: RigidPose, regions: dict, profile_prn_mm: float | None,
               prior_mean_mm: float | None, evidence_mean: float | None, foldovers: int) -> dict:
    """A confidence in [0, 1], the product of what the benchmark showed to go with wrong or worse fits
    (tools/bench_confidence.py; thresholds in [register.quality]): the share of the eyes region bound
    (regions {name: share}), the midline profile's nose tip against the fit's (profile_prn_mm, None:
    not checked), the shape prior fit's mean distance to the scan (prior_mean_mm: a face the prior does
    not span fits looser, and its features are further off), the colour detections' mean confidence
    (evidence_mean, None: no texture), an ambiguous pose, fold-overs. Reasons are given only for terms
    that lowered it below [register.quality] note_below (warnings only where something is wrong)."""
    terms, reasons = {}, []
    if "eyes" in regions:
        terms["coverage"] = _ramp(regions["eyes"], cfg.eyes_bound_none, cfg.eyes_bound_full)
        if terms["coverage"] < cfg.note_below:
            reasons.append(f"only {100 * regions['eyes']:.0f}% of the eyes bound to the scan (partial scan, holes?)")
    if profile_prn_mm is not None:
        terms["profile"] = _ramp(profile_prn_mm, cfg.profile_prn_none_mm, cfg.profile_prn_full_mm)
        if terms["profile"] < cfg.note_below:
            reasons.append(f"the scan's midline profile has its nose tip {profile_prn_mm:.0f} mm from the fit's")
    if prior_mean_mm is not None and np.isfinite(prior_mean_mm):
        terms["residual"] = _ramp(prior_mean_mm, cfg.prior_residual_none_mm, cfg.prior_residual_full_mm)
        if terms["residual"] < cfg.note_below:
            reasons.append(f"the shape prior fits this face loosely ({prior_mean_mm:.2f} mm mean distance): "
                           "features it places may be millimetres off")
    if evidence_mean is not None:
        terms["evidence"] = max(cfg.evidence_floor, _ramp(evidence_mean, 0.0, cfg.evidence_full))
        if terms["evidence"] < cfg.note_below:
            reasons.append(f"the scan's colour image shows the eyes and lips weakly (detections' confidence "
                           f"{evidence_mean:.2f})")
    if pose.runner_up_score > cfg.ambiguity * pose.score:
        terms["ambiguity"] = cfg.ambiguity_penalty
        reasons.append("another pose scored almost as well (ambiguous alignment)")
    if foldovers:
        terms["foldovers"] = cfg.penalty
        reasons.append(f"{foldovers} folded-over triangles")
    c = float(np.prod(list(terms.values()))) if terms else 1.0
    return {"value": round(c, 3), "level": "high" if c >= cfg.high else "medium" if c >= cfg.medium else "low",
            "reasons": reasons, "terms": {k: round(v, 3) for k, v in terms.items()}}


def no_face_reason(quality: "Quality", cfg: QualityConfig) -> str | None:
    """Why a fit holds no face, or None: next to no eyes bound and no eyes or lips in the colour image (or
    no image), or no nose where the fit has one on the midline profile. fit_scan refuses such a fit
    rather than return it (a back half, a crown, a plane: tools/bench_confidence.py)."""
    eyes = quality.region_bound.get("eyes")
    ev = quality.evidence_mean
    if eyes is not None and eyes < cfg.eyes_bound_none and (ev is None or ev < cfg.evidence_none):
        seen = "" if ev is None else f", and the colour image shows no eyes or lips there (confidence {ev:.2f})"
        return f"only {100 * eyes:.0f}% of the generic head's eyes lie on the scan{seen}"
    # the profile alone is no proof: on 2 of 186 good simulated scans its nose tip lay 22-23 mm off a fit
    # good to 0.6-1.2 mm; a scan without a face also binds few eyes or shows no eyes or lips in colour
    weak = (eyes is not None and eyes < cfg.eyes_bound_full) or ev is None or ev < cfg.evidence_full
    if quality.profile_prn_mm is not None and quality.profile_prn_mm >= cfg.profile_prn_none_mm and weak:
        return f"the scan has no nose where the fit puts one (its midline profile's is {quality.profile_prn_mm:.0f} mm away)"
    return None


def scan_noise_report(V: np.ndarray, faces: np.ndarray, face: np.ndarray, surface: ScanSurface, cfg) -> dict | None:
    """The scan's own noise over the face against the fit there ([register.noise] cfg): the scan vertices
    whose nearest fit vertex (V (n, 3)) is one of face (n,) bool and within cfg.face_reach_mm of it; their noise
    (roughness.estimate_noise: local quadric fits at the scan's spacing) and their median distance to the
    fit's surface (faces (m, 3)). excess_mm: that median less the median distance the noise alone puts a
    point off a surface (the target: within 0.1 mm); when the estimate is only an upper bound on the noise
    (a coarse or faceted scan: NoiseEstimate.upper_bound) sigma_at_most_mm and excess_at_least_mm instead.
    None for a point cloud without faces or too few points."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    from .roughness import MEDIAN_ABS_PER_SD, estimate_noise

    scan = surface.mesh
    if cfg is None or not cfg.enabled or not face.any():
        return None
    P = scan.vertices
    step = max(1, len(P) // (8 * cfg.max_points))  # an even subsample: the median needs no more
    sub = np.arange(0, len(P), step)
    d, j = cKDTree(V).query(P[sub], workers=-1)  # the same answer on every core
    on = sub[face[j] & (d < cfg.face_reach_mm)]
    if len(on) < 50:
        return None
    noise = estimate_noise(P, P[on], cfg.neighbours, float(np.median(surface.spacing)), cfg.max_points,
                           tree=surface.vertex_tree(), check_k=cfg.check_neighbours, bound_ratio=cfg.upper_bound_ratio)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.ascontiguousarray(V, np.float32), np.ascontiguousarray(faces, np.uint32))
    s2f = float(np.median(scene.compute_distance(o3d.core.Tensor(np.ascontiguousarray(P[on], np.float32))).numpy()))
    # an upper bound on the noise makes the excess a lower bound: named so, not as a measured excess
    excess = ({"excess_at_least_mm": round(s2f - MEDIAN_ABS_PER_SD * noise.bound_mm, 4)} if noise.upper_bound
              else {"excess_mm": round(s2f - noise.median_abs_mm, 4)})
    return {**noise.report(), "scan_to_fit_median_mm": round(s2f, 4), **excess, "scan_points": int(len(on))}


def fit_quality(local: LocalFit, pose: RigidPose, head, surface: ScanSurface, cfg: QualityConfig,
                rigid_cfg: RigidConfig, bind_normal_deg: float, step: "FeatureStep | None" = None,
                noise_cfg=None) -> Quality:
    """The quality of a local fit, measured against the generic head after its best rigid motion onto
    the fit (the benchmark's definition). A landmark whose vertex binds to the scan (near, normals
    agreeing) is observed; one the scan does not show (under a cap, behind a frontal camera's view) is
    the model's prediction, less certain. step: the feature step (its prior fit, profile check and
    colour detections enter the confidence)."""
    V, bound, distance = local.vertices, local.bound, local.distance
    H = procrustes(V, head.vertices)  # fit -> generic head; its inverse turn takes the head onto the fit
    folds = count_foldovers(V, head.faces, face_normals(head.vertices, head.faces) @ H[:3, :3])
    face_mask = face_vertex_mask(head, rigid_cfg)
    face_bound = float(bound[face_mask].mean())
    visible = visible_face_vertices(V, head, surface, H, rigid_cfg)
    visible_bound = float(bound[visible].mean()) if visible.any() else 0.0
    resid = float(np.median(distance[face_mask & bound])) if (face_mask & bound).any() else float("inf")
    lm_idx = head.points("landmarks")
    li = np.fromiter(lm_idx.values(), np.int64)
    near = bind_vertices(surface, V[li], vertex_normals(V, head.faces)[li], cfg.landmark_observed_mm,
                         bind_normal_deg)["bound"]
    seen = dict(zip(lm_idx, near.tolist()))
    regions = region_bound(bound, head)
    prn_mm = prior_mm = ev_mean = None
    if step is not None:
        first = step.profile[0].check.offsets_mm if step.profile else {}
        prn_mm = first.get("prn")
        prior_mm = step.prior.mean_mm if step.prior is not None else None
        dets = step.evidence.detections if step.evidence is not None else ()
        if dets:  # evidence_anchors returns none without a texture (or with the evidence off)
            ev_mean = float(np.mean([d.confidence for d in dets]))
    return Quality(face_bound, resid, float(distance[bound].mean()) if bound.any() else None,
                   float(np.quantile(distance[bound], 0.95)) if bound.any() else None, folds,
                   tuple(n for n in lm_idx if seen[n]), tuple(n for n in lm_idx if not seen[n]),
                   confidence(cfg, pose, regions, prn_mm, prior_mm, ev_mean, folds), H, regions, prn_mm, ev_mean,
                   visible_bound, int(visible.sum()), scan_noise_report(V, head.faces, visible & bound, surface, noise_cfg))


def prepare_scan(scan: Mesh, fc: FitConfig, seconds: dict | None = None, cleaned=None):
    """Step 1: the scan cleaned ([register] cleanup; else only its large pieces found), checked to be
    head-sized in mm (io.units: the one head-size check): cleanup.clean_for_fit, or cleaned when it
    was made already (a CleanedScan of clean_for_fit(scan, ...) with fc's settings); and its
    ScanSurface (the winding decided on the large pieces). Returns (cleanup.CleanedScan,
    ScanSurface); seconds, when given, gets the steps' times ("cleanup", "surface")."""
    from ..cleanup import clean_for_fit

    t0 = time.perf_counter()
    if cleaned is None:
        cleaned = clean_for_fit(scan, fc.register.cleanup, fc.cleanup)
    t1 = time.perf_counter()
    surface = ScanSurface.build(cleaned.mesh, fc.surface, winding_faces=cleaned.large_faces)
    if seconds is not None:
        seconds["cleanup"], seconds["surface"] = t1 - t0, time.perf_counter() - t1
    return cleaned, surface


@dataclass(frozen=True)
class FeatureStep:
    """Step 3's results: base (n, 3) the shape the RBF warp starts from (the prior fit, or the generic
    head after the similarity), the prior fit and its profile checks (method facefit), the no-prior
    path's automatic fit, and the feature points."""

    base: np.ndarray
    prior: PriorFit | None
    profile: tuple[ProfileRefit, ...]
    nonrigid: NonrigidFit | None
    features: FeaturePoints
    evidence: EvidenceRefit | None = None
    plain_features: FeaturePoints | None = None  # the feature points without the colour detections
    hair: "HairRows | None" = None  # hair found after the prior's stiff rounds (register/hair.py)


def _automatic(points: dict, head) -> FeaturePoints:
    names, idx, pos = _one_point_per_vertex(points, head)
    return FeaturePoints(tuple(names), idx, pos, "automatic")


def feature_step(pose: RigidPose, scan: Mesh, surface: ScanSurface, given: GivenPoints | None, fc: FitConfig,
                 head, method: str, scan_samples, seconds: dict) -> FeatureStep:
    """Step 3 from a rigid pose: the shape prior fit (method facefit; with the profile re-fits on
    automatic fits) or, without the prior, the affine ICP and Laplacian refinement of automatic fits;
    the feature points given, or read off that fit. seconds gets "shape_prior_load"."""
    S = pose.similarity
    _, R, _ = decompose_similarity(S)
    G = apply_transform(S, head.vertices)
    forward = R @ np.array([0.0, 0.0, 1.0])
    anchors = None if given is None else given.anchors()
    features = None if given is None else FeaturePoints(given.names, given.vertices, given.positions, "file")
    if method == "facefit" and fc.prior.enabled:
        # a fit inside the span of MakeHuman's targets: right along the surface, not only near it
        from .shape_prior import load_shape_prior

        t1 = time.perf_counter()
        prior = load_shape_prior(head, fc.prior)
        seconds["shape_prior_load"] = time.perf_counter() - t1
        prior_points = (sample_surface(scan, fc.prior.symmetric_points, seed=3, face_normal=surface.face_normal)
                        if max(fc.prior.symmetric_weights) > 0 else None)
        # a coarse partial scan: stiffer rounds (prior_lambda_scale); not with given points, which hold
        # the face themselves
        lam_scale = prior_lambda_scale(G, surface, fc.prior) if given is None else 1.0
        # the ears: thin and folded, their closest points bend the span's ear targets into fold-overs
        vw = np.ones(head.n_vertices)
        vw[np.concatenate([head.ear_vertices("l"), head.ear_vertices("r")])] = fc.prior.ear_weight
        bind_deg = fc.surface.bind_normal_deg
        fit, vw, prior_points, hair = prior_under_hair(prior, head, surface, S, fc, bind_deg, lam_scale, anchors,
                                                       prior_points, vw)
        checks: tuple[ProfileRefit, ...] = ()
        if given is None:
            for _ in range(fc.profile.passes if fc.profile.enabled else 0):
                fit, check = profile_refit(prior, head, scan, surface, fit, fc.profile, fc.prior, bind_deg, prior_points,
                                           vw)
                checks += (check,)
                if not check.refit:
                    break  # the fit agrees with the profile (or the re-fit was no better)
        # the eye corners and lips the scan's colour image shows, where the prior put them elsewhere
        fit, evidence = evidence_refit(prior, head, scan, surface, fit, given, fc.evidence, fc.prior, bind_deg,
                                       prior_points, vw, fc.shape_evidence)
        if given is None:
            features = _automatic(automatic_feature_points(fit.vertices, head, surface, forward, fc.features), head)
        plain = features
        if evidence.pinned:
            features = with_evidence(features, evidence.used, head)
        return FeatureStep(fit.vertices, fit, checks, None, features, evidence, plain, hair)
    if given is not None:
        return FeatureStep(G, None, (), None, features)
    nr, bind_deg = fc.nonrigid, fc.surface.bind_normal_deg
    G0, A = G, None
    if nr.affine_iterations > 0:
        G0, A = affine_refine(G, head.faces, surface, nr, bind_deg)
    ref_n = face_normals(head.vertices, head.faces) @ R.T  # the generic head's normals after the similarity
    auto_fit, nr_rep = nonrigid_refine(G0, head.faces, surface, nr, bind_deg, reference_normals=ref_n,
                                       scan_samples=scan_samples)
    features = _automatic(automatic_feature_points(auto_fit, head, surface, forward, fc.features), head)
    return FeatureStep(G, None, (), NonrigidFit(auto_fit, A, nr_rep), features)


def _pin_vertices(ev: "EvidenceRefit | None", head, cfg: EvidenceConfig, used: dict | None = None) -> dict | None:
    """{model vertex: (3,) scan point} of the points pinning the warp (ev.used, or used), held by the fold
    repair with [register.evidence] hold_pins; None when there are none or they are not held."""
    used = (ev.used if ev is not None and ev.pinned else {}) if used is None else used
    if not used or not cfg.hold_pins:
        return None
    pts = model_points(head)
    return {pts[n]: np.asarray(p, np.float64) for n, p in used.items()}


def _pin_names(used: dict, vertices, head) -> tuple[str, ...]:
    """The names among used {name: (3,)} whose model vertex is in vertices (k,) int."""
    pts = model_points(head)
    v = set(int(i) for i in vertices)
    return tuple(n for n in sorted(used) if pts[n] in v)


def folding_pins(used: dict, extra: np.ndarray, released, head, rings: int) -> dict[str, str]:
    """{name: why} of the pinned points (used {name: (3,)}) to unpin: those within rings rings (of the
    model's mesh) of extra (n,) bool, the vertices the repair re-filled with the pins and not without them,
    and those whose holding the repair released (released (k,) int vertices)."""
    pts = model_points(head)
    near = grow_rings(extra, vertex_adjacency(len(extra), head.faces), rings)
    rel = set(int(i) for i in released)
    out = {}
    for n in sorted(used):
        if pts[n] in rel:
            out[n] = "holding it through the fold repair left a fold or grew the re-filled patch"
        elif near[pts[n]]:
            out[n] = f"within {rings} rings of the patch the fold repair re-filled only with the points pinned"
    return out


def _unpin_folding(local: LocalFit, warp: Warp, step: FeatureStep, head, surface: ScanSurface, anchors: dict | None,
                   fc: FitConfig, hair_rows: np.ndarray | None) -> tuple[LocalFit, Warp, FeatureStep]:
    """The pinned fit's repair re-filled more than [register.evidence] max_repaired_vertices: the fit
    without the pinned points tells what of it the pinning did (hair, a cap's edge or a crease of the scan
    re-fill both fits alike). When the pinning re-fills that many more, the points pinned near the extra
    patch (folding_pins; with unpin = "folding") are unpinned and the fit redone with the others; when
    that still re-fills too many more, or with unpin = "all", every point is unpinned (the fit without
    them; the prior re-fit, when kept, stays). Returns (local, warp, step) of the fit kept."""
    ev, ec = step.evidence, fc.evidence
    repaired = local.foldover_repaired
    plain = warp_to_points(step.base, step.plain_features, fc.warp, fc.rbf)
    plain_local = local_fit(plain.vertices, step.base, head, surface, anchors, fc.local, fc.unfold,
                            fc.surface.bind_normal_deg, fc.texture, hair_rows)
    if repaired - plain_local.foldover_repaired <= ec.max_repaired_vertices:
        released = _pin_names(ev.used, local.pins_released, head)
        return local, warp, dataclasses.replace(step, evidence=dataclasses.replace(ev, released=released))
    why = f"pinned, the fold-over repair re-filled {repaired} vertices ({plain_local.foldover_repaired} without pins)"
    if ec.unpin == "folding":
        extra = local.repaired & ~plain_local.repaired
        folding = folding_pins(ev.used, extra, local.pins_released, head, ec.pin_rings)
        kept = {n: p for n, p in ev.used.items() if n not in folding}
        if folding and kept:
            features = with_evidence(step.plain_features, kept, head)
            some = warp_to_points(step.base, features, fc.warp, fc.rbf)
            some_local = local_fit(some.vertices, step.base, head, surface, anchors, fc.local, fc.unfold,
                                   fc.surface.bind_normal_deg, fc.texture, hair_rows,
                                   pins=_pin_vertices(ev, head, ec, kept), pin_rings=ec.pin_rings)
            if some_local.foldover_repaired - plain_local.foldover_repaired <= ec.max_repaired_vertices:
                unpinned = {n: f"{w} ({why})" for n, w in folding.items()}
                evidence = dataclasses.replace(ev, used=ev.used if ev.refit else kept, unpinned=unpinned,
                                               unpinned_repaired=repaired,
                                               released=_pin_names(kept, some_local.pins_released, head))
                return some_local, some, dataclasses.replace(step, features=features, evidence=evidence)
    unpinned = {n: f"every point unpinned ({why}; with the others kept the repair still re-filled too many)"
                if ec.unpin == "folding" else f"every point unpinned ({why})" for n in sorted(ev.used)}
    evidence = dataclasses.replace(ev, used={} if not ev.refit else ev.used, pinned=False, unpinned=unpinned,
                                   unpinned_repaired=repaired)
    return plain_local, plain, dataclasses.replace(step, features=step.plain_features, evidence=evidence)


def fit_from_pose(pose: RigidPose, scan: Mesh, surface: ScanSurface, given: GivenPoints | None, fc: FitConfig,
                  head, method: str) -> PoseFit:
    """Steps 3-5 and the quality from a rigid pose."""
    seconds: dict[str, float] = {}
    S = pose.similarity
    _, R, _ = decompose_similarity(S)
    G = apply_transform(S, head.vertices)
    ref_n = face_normals(head.vertices, head.faces) @ R.T  # the generic head's normals after the similarity
    nr = fc.nonrigid
    use_prior = method == "facefit" and fc.prior.enabled

    t0 = time.perf_counter()
    scan_samples = (sample_surface(scan, nr.symmetric_points, seed=2, face_normal=surface.face_normal)
                    if nr.symmetric_weight > 0 else None)  # only the refinement's scan -> model term needs them
    step = feature_step(pose, scan, surface, given, fc, head, method, scan_samples, seconds)
    seconds["feature_points"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    warp = warp_to_points(step.base, step.features, fc.warp, fc.rbf)
    seconds["rbf_warp"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    W = warp.vertices
    hair_report = None if step.hair is None else step.hair.report
    if method == "paper":
        c = surface.closest(W)
        uv = c["uv"] if c["uv"] is not None else np.full((len(W), 2), np.nan)
        local = LocalFit(c["point"], uv, np.ones(len(W), bool), c["distance"])
    else:
        anchors = None if given is None else given.anchors()
        start = W if step.nonrigid is None else step.nonrigid.vertices
        refinement = None
        if (not use_prior and (step.nonrigid is None or nr.refine_after_rbf)) or (use_prior and fc.prior.refine):
            start, refinement = nonrigid_refine(W, head.faces, surface, nr, fc.surface.bind_normal_deg,
                                                anchors=anchors, reference_normals=ref_n, scan_samples=scan_samples)
        hair_rows = None
        if step.hair is not None and fc.hair.unbind:  # the rows the prior kept out are kept out here too
            hair_rows = step.hair.weights(fc.hair.prior_weight, fc.hair.colour_prior_weight, fc.hair.rough_share) < 1.0
            hair_rows = hair_rows if hair_rows.any() else None
        if step.hair is not None:
            kept_out = step.hair.weights(fc.hair.prior_weight, fc.hair.colour_prior_weight, fc.hair.rough_share) < 1.0
            hair_report = {**step.hair.report, "kept_out_of_prior": int(kept_out.sum()),
                           "unbound": 0 if hair_rows is None else int(hair_rows.sum())}
        ev = step.evidence
        pinning = ev is not None and ev.pinned and bool(ev.used)
        local = local_fit(start, step.base if use_prior else G, head, surface, anchors, fc.local, fc.unfold,
                          fc.surface.bind_normal_deg, fc.texture, hair_rows, pins=_pin_vertices(ev, head, fc.evidence),
                          pin_rings=fc.evidence.pin_rings)
        if pinning and local.foldover_repaired > fc.evidence.max_repaired_vertices:
            local, warp, step = _unpin_folding(local, warp, step, head, surface, anchors, fc, hair_rows)
        elif pinning and local.pins_released:
            step = dataclasses.replace(step, evidence=dataclasses.replace(
                ev, released=_pin_names(ev.used, local.pins_released, head)))
        local = dataclasses.replace(local, refinement=refinement)
    seconds["local_deformation"] = time.perf_counter() - t0

    quality = fit_quality(local, pose, head, surface, fc.quality, fc.rigid, fc.surface.bind_normal_deg, step, fc.noise)
    scan_from_head = step.prior.similarity if step.prior is not None else S
    return PoseFit(pose, scan_from_head, step.prior, step.profile, step.nonrigid, step.features, warp, local,
                   quality, seconds, step.evidence, hair_report)


def retry_poses(first: PoseFit | FacefitError, pose: RigidPose, fit_one) -> tuple[PoseFit, PoseRetry]:
    """The fit binding the most of the face among the first (a PoseFit, or the FacefitError it raised)
    and the fits from each of the search's clearly different runner-up poses (pose.alternatives;
    fit_one(RigidPose) -> PoseFit). On a one-sided scan the search can prefer a half turn whose fit
    binds next to nothing (or fails), while the right pose among the runners-up binds 40 % of the face
    and more."""
    t0 = time.perf_counter()
    fits = {} if isinstance(first, FacefitError) else {0: first}
    for k, alt in enumerate(pose.alternatives, 1):
        alt_pose = RigidPose(alt.similarity, alt.score, pose.score, f"alternative {k}", (), pose.search)
        try:
            fits[k] = fit_one(alt_pose)
        except FacefitError:
            continue
    if not fits:
        raise first
    bound = [fits[k].quality.face_bound_fraction if k in fits else None for k in range(len(pose.alternatives) + 1)]
    chosen = max(fits, key=lambda k: bound[k])
    retry = PoseRetry(str(first) if isinstance(first, FacefitError) else None,
                      tuple(None if b is None else round(b, 3) for b in bound), chosen, time.perf_counter() - t0)
    return fits[chosen], retry


# -------------------------------------------------------------------------------------------
# the orchestrator


def fit_scan(scan: Mesh, landmarks: dict | None = None, cfg: dict | None = None, method: str = "facefit",
             head=None, initial_similarity: np.ndarray | None = None, cleaned=None) -> FitResult:
    """The fit of _fit_scan (arguments and result there), with BLAS on one thread: OpenBLAS splits a
    product's sums differently with more threads (2 threads moved vertices by up to 2.6e-6 mm), and the
    same input must give the same fit bit for bit, whatever OPENBLAS_NUM_THREADS is."""
    if os.environ.get("FACEFIT_BLAS_ONE_THREAD") == "1" and os.environ.get("OPENBLAS_NUM_THREADS") == "1":
        # the CLI started BLAS on one thread (cli.py): finding its libraries to limit them costs 8 ms
        return _fit_scan(scan, landmarks, cfg, method, head, initial_similarity, cleaned)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _fit_scan(scan, landmarks, cfg, method, head, initial_similarity, cleaned)


def _fit_scan(scan: Mesh, landmarks: dict | None = None, cfg: dict | None = None, method: str = "facefit",
              head=None, initial_similarity: np.ndarray | None = None, cleaned=None) -> FitResult:
    """Fit the generic head to scan (a Mesh in mm, any pose). landmarks: {name: (3,)} any subset of the
    model's landmarks / feature points in the scan's frame (mm), or None for a fully automatic fit.
    cfg: a configuration dict (load_config()'s; None: the default one).

    initial_similarity: an optional 4x4 similarity scan_from_head (generic head frame -> scan frame, mm)
    that replaces the rigid normalisation (step 2). A debugging / benchmark hook (start from the true
    pose to measure the later steps alone), also useful for scans that are already aligned.

    cleaned: step 1's cleanup.clean_for_fit(scan, ...) of cfg's settings when it was made already
    (`facefit fit` makes it in the process that reads the scan); None: made here. Not used for a scan
    of more than [scan_resolution] max_vertices, whose decimated copy is cleaned.

    An automatic fit from the pose search that binds under retry_face_bound of the inner face (or
    fails) is redone from the search's runner-up poses (retry_poses; report "pose_retry")."""
    from ..generic import load_generic_head

    seconds: dict[str, float] = {}
    t_all = t0 = time.perf_counter()
    if method not in METHODS:
        raise FacefitError(f"unknown fit method '{method}': expected one of {', '.join(METHODS)}")
    cfg = cfg or load_config()
    fc = fit_config(cfg)
    head = head or load_generic_head()
    if not isinstance(scan, Mesh):
        raise FacefitError(f"fit_scan needs a facefit Mesh, got {type(scan).__name__}: read it with facefit.io.read_scan")
    check_finite(scan.vertices, "scan")
    from .decimate import fit_decimated, needs_decimation  # scan_resolution hook: millions of vertices

    if needs_decimation(scan, cfg):
        return fit_decimated(scan, landmarks, cfg, method, head, initial_similarity, fit_scan)
    if scan.n_vertices < fc.register.min_scan_points:
        raise FacefitError(f"scan has only {scan.n_vertices} points: a face needs at least {fc.register.min_scan_points}")
    if initial_similarity is not None:
        S0 = np.asarray(initial_similarity, np.float64)
        if S0.shape != (4, 4) or not np.isfinite(S0).all() or not np.allclose(S0[3], [0, 0, 0, 1]):
            raise FacefitError("initial_similarity must be a finite 4x4 similarity matrix (last row 0 0 0 1)")
        check_scale(S0, fc.rigid, "initial_similarity scales the generic head by", "give it in mm, head -> scan")

    # 1. cleanup and the scan surface ----------------------------------------------------
    cleaned, surface = prepare_scan(scan, fc, seconds, cleaned)
    mesh = cleaned.mesh
    if method == "facefit" and fc.prior.enabled and fc.evidence.enabled and scan.texture is not None:
        from ..threads import in_thread
        from .evidence import prepare_lab

        in_thread(prepare_lab)  # the colour evidence's first Lab conversion, made ready beside the fit

    # 2. rigid normalisation ----------------------------------------------------------
    t0 = time.perf_counter()
    given = given_points(landmarks, head, surface, fc.register) if landmarks else None
    if initial_similarity is not None:
        pose = pose_from_similarity(mesh, surface, head, S0, fc.rigid, "initial")
    elif given is not None and len(given.names) >= 3:
        S = procrustes(head.vertices[given.vertices], given.positions, scale=True)
        check_scale(S, fc.rigid, "the landmarks imply a head",
                    "check their names, sides (_l is the subject's left) and units")
        pose = pose_from_similarity(mesh, surface, head, S, fc.rigid, "landmarks", fc.rigid.landmark_iterations)
    else:
        pose = search_pose(mesh, surface, head, cleaned.large_faces, fc.rigid, fc.surface)
    seconds["rigid"] = time.perf_counter() - t0

    def fit_one(p: RigidPose) -> PoseFit:
        return fit_from_pose(p, mesh, surface, given, fc, head, method)

    retry = None
    if given is None and method == "facefit" and pose.alternatives:
        try:
            first = fit_one(pose)
            fit = first if first.quality.face_bound_fraction >= fc.register.retry_face_bound else None
        except FacefitError as e:
            first, fit = e, None
        if fit is None:
            fit, retry = retry_poses(first, pose, fit_one)
    else:
        fit = fit_one(pose)
    reason = no_face_reason(fit.quality, fc.quality)
    if reason is not None:
        raise FacefitError(f"no face found: {reason}: give a face scan (eyes, nose and mouth in view), or check --units")
    seconds.update(fit.seconds)
    if retry is not None:
        seconds["pose_retry"] = retry.seconds
    seconds["total"] = time.perf_counter() - t_all
    report = fit_report(method, scan, cleaned, given, fit, retry, seconds)
    report["generic_head"] = head.fingerprint()  # a shape model refuses fits of another generic head
    lm_idx = head.points("landmarks")
    V = fit.local.vertices
    return FitResult(V, head.faces.copy(), fit.local.uv, fit.local.bound, fit.local.distance, fit.scan_from_head,
                     apply_transform(fit.quality.head_from_fit, V), {n: V[i].copy() for n, i in lm_idx.items()},
                     report)


def load_fit_resources(cfg: dict) -> None:
    """Load what the fit's steps load on first use: the generic head and the shape prior (their
    per-process caches), and the modules imported inside the steps (the hair test, the profile, the
    colour and shape evidence with OpenCV, scipy.ndimage), as the configuration cfg will use them.
    `facefit fit` calls it while its child process reads and cleans the scan, so that this time is
    spent while this process would otherwise wait (0.1-0.2 s of CPU on an idle machine); the fit
    itself then finds them loaded."""
    import importlib

    from ..generic import load_generic_head

    fc = fit_config(cfg)
    head = load_generic_head()
    modules = ["scipy.ndimage", "threadpoolctl", "facefit.register.decimate"]
    if fc.prior.enabled:
        from .shape_prior import load_shape_prior

        load_shape_prior(head, fc.prior)
        modules += ["facefit.register.profile"] if fc.profile.enabled else []
        modules += ["facefit.register.evidence"] + (["cv2"] if fc.evidence.enabled else [])
        modules += ["facefit.register.shape_evidence"] if fc.shape_evidence.enabled else []
        modules += ["facefit.register.hair", "facefit.texture.binding"] if fc.hair is not None and fc.hair.enabled else []
    for name in modules:
        importlib.import_module(name)


CRISP_LANDMARKS = ("en_l", "en_r", "ex_l", "ex_r", "prn", "sn", "ch_l", "ch_r", "ls", "li", "sto", "pg")


def feature_sources(given: GivenPoints | None, fit) -> dict:
    """{landmark: where its feature point came from} for the crisp landmarks: "file" (given), "colour"
    (the scan's image, register/evidence.py), "geometry" (the scan's shape, register/shape_evidence.py),
    "colour+geometry" (both, averaged), "profile" (the midline profile's re-fit) or "prior" (read off the
    prior fit; with given points, the points not given)."""
    given_names = set(given.names) if given is not None else set()
    evidence = fit.evidence.used if fit.evidence is not None else {}
    profile = {n for c in fit.profile for n in c.refit}
    return {n: "file" if n in given_names else fit.evidence.source(n) if n in evidence else "profile" if n in profile
            else "prior" for n in CRISP_LANDMARKS}


def fit_report(method: str, scan: Mesh, cleaned, given: GivenPoints | None, fit: PoseFit, retry: PoseRetry | None,
               seconds: dict) -> dict:
    """report.json of a fit, assembled once from the steps' results (output only)."""
    report: dict = {"method": method, "scan_vertices": scan.n_vertices, "scan_faces": len(scan.faces)}
    if cleaned.report:
        report["cleanup"] = cleaned.report
    if given is not None:
        report.update(landmarks_unknown=list(given.unknown), landmarks_used=list(given.names),
                      landmarks_dropped_off_surface=dict(given.dropped_mm))
    report["rigid"] = fit.pose.report()
    if fit.prior is not None:
        report["shape_prior_lambda_scale"] = round(fit.prior.lambda_scale, 3)
        report["shape_prior"] = fit.prior.report
        if given is None:
            report["feature_checks"] = [c.report() for c in fit.profile]
    if fit.nonrigid is not None:
        if fit.nonrigid.affine is not None:
            report["affine"] = fit.nonrigid.affine[:3, :3].round(4).tolist()
        report["automatic_fit"] = fit.nonrigid.report
    report["feature_points"] = {"source": fit.features.source, "count": len(fit.features.names),
                                "sources": feature_sources(given, fit)}
    if fit.evidence is not None:
        report["evidence"] = fit.evidence.report()
    if fit.warp.note is not None:
        report["rbf_skipped" if fit.warp.skipped else "rbf_affine"] = fit.warp.note
    loc = fit.local
    if method != "paper":
        if loc.refinement is not None:
            report["refinement"] = loc.refinement
        if loc.given_slid_mm is not None:
            report["given_points_slid_mm"] = loc.given_slid_mm
        report["unfolded_vertices"] = loc.unfolded
        report["foldover_repaired_vertices"] = loc.foldover_repaired
        if loc.hair is not None:
            report["hair_unbound"] = loc.hair
    if fit.hair is not None:
        report["hair"] = fit.hair
    q = fit.quality
    report.update({
        "bound": int(loc.bound.sum()), "vertices": len(loc.vertices), "face_bound_fraction": q.face_bound_fraction,
        "visible_face_bound_fraction": q.visible_face_bound_fraction, "visible_face_vertices": q.visible_face_vertices,
        "region_bound_fraction": {k: round(v, 3) for k, v in q.region_bound.items()},
        "residual_mm": {"median_face": q.median_face_mm, "mean_bound": q.mean_bound_mm, "p95_bound": q.p95_bound_mm},
        "foldovers": q.foldovers, "scale": fit.pose.scale, "scan_noise": q.scan_noise,
        "landmarks_observed": list(q.observed), "landmarks_predicted": list(q.predicted), "confidence": q.confidence,
    })
    report["seconds"] = {k: round(v, 4) for k, v in seconds.items()}
    if retry is not None:
        report["pose_retry"] = {"first_failed": retry.first_failed,
                                "face_bound_fractions": list(retry.face_bound_fractions), "chosen": retry.chosen}
    return report
