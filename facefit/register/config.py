"""The registration's configuration sections as typed, frozen dataclasses (no numpy: `load_config` imports
this module to check a user's file before any work). The values live in facefit/data/default.toml, each
with a comment saying what it trades; here only types, ranges and choices.

    [register]           the orchestrator (fit_scan): input checks, cleanup on/off, the pose retry
    [register.surface]   the scan surface: normals, rims, what binds (ScanSurface, bind_vertices)
    [register.rigid]     step 2, the pose search and ICP (rigid.py)
    [register.prior]     step 3, the shape prior fit (shape_prior.py)
    [register.profile]   step 3, the midline profile check of automatic fits (profile.py)
    [register.features]  step 3, automatic feature points read off a fit (features.py)
    [register.nonrigid]  the Laplacian refinement and affine ICP (local.py; prior.enabled = false, or prior.refine)
    [register.warp]      step 4, the RBF warp (warp.py; the kernel in [rbf])
    [register.local]     step 5, the local deformation and its fold-over repair (local.py)
    [register.unfold]    step 5, the last fold-over repair (local.unfold_triangles)
    [register.quality]   the report's confidence and observed landmarks
    [register.evidence]  step 3, feature points from the scan's colour image (evidence.py)
    [register.shape_evidence]  step 3, feature points from the scan's geometry (shape_evidence.py)
    [cleanup]            facefit.cleanup.clean_scan
    [rbf]                facefit.rbf (THE interpolator)
"""
from __future__ import annotations

from dataclasses import dataclass

from ..config import Section, spec

METHODS = ("facefit", "paper")  # fit_scan's methods: the shape-prior fit (default) and the paper's
KERNELS = ("multiquadric", "inverse_multiquadric", "gaussian", "thin_plate", "biharmonic")  # rbf.KERNELS

POS = (0.0, None)
FRACTION = (0.0, 1.0)
COUNT = (0, None)
ANGLE = (0.0, 180.0)


@dataclass(frozen=True)
class RegisterConfig(Section):
    min_scan_points: int = spec(range=(1, None))
    cleanup: bool = spec()
    landmark_max_off_mm: float = spec(range=POS)
    landmark_max_far_fraction: float = spec(range=FRACTION)
    retry_face_bound: float = spec(range=FRACTION)


@dataclass(frozen=True)
class SurfaceConfig(Section):
    rim_spacings: float = spec(range=POS)
    normal_scale_mm: float = spec(range=POS)
    rigid_normal_scale_mm: float = spec(range=POS)
    bind_normal_deg: float = spec(range=ANGLE)


@dataclass(frozen=True)
class RigidConfig(Section):
    face_min_z_frac: float = spec(range=FRACTION)
    face_min_y_frac: float = spec(range=FRACTION)
    scan_points: int = spec(range=(1, None))
    template_points: int = spec(range=(1, None))
    coarse_points: int = spec(range=(1, None))
    coarse_scan_points: int = spec(range=(1, None))
    icp_iterations: int = spec(range=COUNT)
    fine_iterations: int = spec(range=COUNT)
    landmark_iterations: int = spec(range=COUNT)
    keep_best: int = spec(range=(1, None))
    trim: float = spec(range=FRACTION)
    icp_normal_deg: float = spec(range=ANGLE)
    inlier_mm: float = spec(range=POS)
    score_normal_deg: float = spec(range=ANGLE)
    scale_min: float = spec(range=POS)
    scale_max: float = spec(range=POS)
    step_scale_max: float = spec(range=POS)
    step_rotation_max_rad: float = spec(range=POS)
    min_correspondences: int = spec(range=COUNT)
    use_fpfh: bool = spec()
    fpfh_voxel_mm: float = spec(range=POS)
    fpfh_ransac_iterations: int = spec(range=(1, None))
    fpfh_radius_voxels: float = spec(range=POS)
    fpfh_max_neighbours: int = spec(range=(1, None))
    fpfh_match_voxels: float = spec(range=POS)
    fpfh_edge_similarity: float = spec(range=FRACTION)
    fpfh_confidence: float = spec(range=FRACTION)
    fpfh_seed: int = spec(range=(0, None))
    tip_neighbours: int = spec(range=(2, None))
    prominence_agree_deg: float = spec(range=ANGLE)
    projected_sampling: bool = spec()
    tip_candidates: int = spec(range=(1, None))
    tip_separation_mm: float = spec(range=POS)
    tip_radius_mm: float = spec(range=POS)
    rolls: int = spec(range=(1, None))
    wide_candidates: int = spec(range=COUNT)
    wide_rolls: int = spec(range=(1, None))
    cascade_score: float = spec(range=FRACTION)
    cascade_ambiguity: float = spec(range=POS)
    wide_starts: int = spec(range=COUNT)
    first_points: int = spec(range=(1, None))
    grid_mm: float = spec(range=POS)
    query_workers: int = spec(range=(-1, None))
    batch_iterations: tuple[int, ...] = spec(range=COUNT)
    batch_keep: int = spec(range=(1, None))
    batch_max_mm: float = spec(range=POS)
    first_score_fraction: float = spec(range=POS)
    start_score_fraction: float = spec(range=POS)
    second_batch_fraction: float = spec(range=POS)
    coarse_score_extra_deg: float = spec(range=ANGLE)
    distinct_deg: float = spec(range=ANGLE)
    distinct_mm: float = spec(range=POS)
    refine_points: int = spec(range=(1, None))
    fine_trim: float = spec(range=FRACTION)
    fine_max_mm: float = spec(range=POS)
    side_weight: float = spec(range=POS)
    side_band_mm: float = spec(range=POS)
    fallback_score: float = spec(range=FRACTION)
    extra_starts: int = spec(range=COUNT)
    head_points: int = spec(range=(1, None))
    coverage_mm: float = spec(range=POS)
    coverage_weight: float = spec(range=FRACTION)
    coverage_min_points: int = spec(range=COUNT)
    inner_face_min_triangles: int = spec(range=COUNT)
    min_score: float = spec(range=FRACTION)
    alternatives: int = spec(range=COUNT)
    alternative_min_deg: float = spec(range=ANGLE)
    alternative_min_mm: float = spec(range=POS)


@dataclass(frozen=True)
class PriorConfig(Section):
    enabled: bool = spec()
    folders: tuple[str, ...] = spec()
    targets_half: str = spec(choices=("all", "a", "b"))
    targets_split_seed: int = spec(range=COUNT)
    components: int = spec(range=(1, None))
    energy: float = spec(range=FRACTION)
    lambdas: tuple[float, ...] = spec(range=POS)
    max_mm: tuple[float, ...] = spec(range=POS)
    symmetric_weights: tuple[float, ...] = spec(range=POS)
    coarse_spacing_mm: float = spec(range=POS)
    coverage_mm: float = spec(range=POS)
    coverage_full: float = spec(range=FRACTION)
    coverage_partial: float = spec(range=FRACTION)
    inner: int = spec(range=(1, None))
    point_weight: float = spec(range=POS)
    vertices: int = spec(range=COUNT)
    refine: bool = spec()
    anchor_weight: float = spec(range=POS)
    symmetric_points: int = spec(range=(1, None))
    ear_weight: float = spec(range=POS)
    joint_similarity: bool = spec()
    remove_similarity: bool = spec()
    scale_step_max: float = spec(range=POS)
    rotation_step_max_deg: float = spec(range=ANGLE)
    min_bound_vertices: int = spec(range=COUNT)

    def __post_init__(self):
        from ..errors import FacefitError

        if not (len(self.lambdas) == len(self.max_mm) == len(self.symmetric_weights)):
            raise FacefitError("register.prior lambdas, max_mm and symmetric_weights give one value per round: "
                               "make them the same length")


@dataclass(frozen=True)
class ProfileConfig(Section):
    enabled: bool = spec()
    passes: int = spec(range=COUNT)
    min_points: int = spec(range=(2, None))
    bin_mm: float = spec(range=POS)
    smooth_mm: float = spec(range=POS)
    max_gap_mm: float = spec(range=POS)
    margin_mm: float = spec(range=POS)
    margin_below_mm: float = spec(range=POS)
    depth_mm: float = spec(range=POS)
    cloud_halfwidth_mm: float = spec(range=POS)
    prn_window_mm: float = spec(range=POS)
    notch_mm: float = spec(range=POS)
    notch_min_mm: float = spec(range=POS)
    sto_below_prn_mm: tuple[float, ...] = spec(range=POS)
    sto_candidates: int = spec(range=(1, None))
    sto_separation_mm: float = spec(range=POS)
    sto_other_min_mm: float = spec(range=POS)
    pg_enabled: bool = spec()
    pg_below_sto_mm: tuple[float, ...] = spec(range=POS)
    pg_fold_mm: float = spec(range=POS)
    pg_bulge_mm: float = spec(range=POS)
    refit_mm: float = spec(range=POS)
    refit_first_round: int = spec(range=COUNT)
    anchor_weight: float = spec(range=POS)
    accept_worse: float = spec(range=POS)


@dataclass(frozen=True)
class FeaturesConfig(Section):
    snap_min_separation_mm: float = spec(range=POS)
    snap_max_mm: float = spec(range=POS)
    prn_refine_mm: float = spec(range=POS)


@dataclass(frozen=True)
class NonrigidConfig(Section):
    alphas: tuple[float, ...] = spec(range=POS)
    max_mm: tuple[float, ...] = spec(range=POS)
    inner: int = spec(range=(1, None))
    cg_iterations: int = spec(range=(1, None))
    freeze_rings: int = spec(range=COUNT)
    affine_iterations: int = spec(range=COUNT)
    affine_max_mm: float = spec(range=POS)
    affine_reg: float = spec(range=POS)
    affine_trim: float = spec(range=FRACTION)
    affine_min_bound: int = spec(range=COUNT)
    symmetric_weight: float = spec(range=POS)
    symmetric_points: int = spec(range=(1, None))
    anchor_weight: float = spec(range=POS)
    refine_after_rbf: bool = spec()


@dataclass(frozen=True)
class WarpConfig(Section):
    min_points: int = spec(range=(1, None))
    affine_min_spread: float = spec(range=FRACTION)


@dataclass(frozen=True)
class LocalConfig(Section):
    bind_max_mm: float = spec(range=POS)
    foldover_passes: int = spec(range=COUNT)
    foldover_rings: int = spec(range=COUNT)
    hair_from_colour: bool = spec()


@dataclass(frozen=True)
class UnfoldConfig(Section):
    area_fraction: float = spec(range=FRACTION)
    max_passes: int = spec(range=COUNT)
    step_edges: float = spec(range=POS)
    reach_edges: float = spec(range=POS)
    given_reach_edges: float = spec(range=POS)


@dataclass(frozen=True)
class QualityConfig(Section):
    landmark_observed_mm: float = spec(range=POS)
    eyes_bound_none: float = spec(range=FRACTION)
    eyes_bound_full: float = spec(range=FRACTION)
    evidence_none: float = spec(range=FRACTION)
    profile_prn_full_mm: float = spec(range=POS)
    profile_prn_none_mm: float = spec(range=POS)
    prior_residual_full_mm: float = spec(range=POS)
    prior_residual_none_mm: float = spec(range=POS)
    evidence_full: float = spec(range=(0.01, 1.0))
    evidence_floor: float = spec(range=FRACTION)
    ambiguity: float = spec(range=POS)
    ambiguity_penalty: float = spec(range=FRACTION)
    penalty: float = spec(range=FRACTION)
    note_below: float = spec(range=FRACTION)
    high: float = spec(range=FRACTION)
    medium: float = spec(range=FRACTION)


@dataclass(frozen=True)
class CleanupConfig(Section):
    duplicate_vertex_tol_mm: float = spec(range=POS)
    degenerate_area_rel: float = spec(range=POS)
    outlier_edge_factor: float = spec(range=POS)
    spike_edge_factor: float = spec(range=POS)
    min_piece_area_fraction: float = spec(range=FRACTION)
    near_piece_area_fraction: float = spec(range=FRACTION)
    near_piece_gap_mm: float = spec(range=POS)
    cloud_outlier_neighbors: int = spec(range=(1, None))
    cloud_outlier_std_ratio: float = spec(range=POS)


@dataclass(frozen=True)
class RBFConfig(Section):
    kernel: str = spec(choices=KERNELS)
    affine: bool = spec()
    smoothing: float = spec(range=POS)


EVIDENCE_NAMES = ("en_l", "en_r", "ex_l", "ex_r", "ch_l", "ch_r", "ls", "li")  # what evidence.colour_features finds


@dataclass(frozen=True)
class EvidenceConfig(Section):
    enabled: bool = spec()
    landmarks: list = spec(doc="the detections the fit may use (a subset of EVIDENCE_NAMES)")
    pixel_mm: float = spec(range=(0.01, 5.0))
    depth_mm: float = spec(range=POS)
    min_valid: float = spec(range=FRACTION)
    smooth_mm: float = spec(range=POS)
    seed_mm: float = spec(range=POS)
    separation_full: float = spec(range=(0.01, 1.0))
    max_offset_mm: float = spec(range=POS)
    min_confidence: float = spec(range=FRACTION)
    eye_margin_mm: float = spec(range=POS)
    eye_height_mm: float = spec(range=POS)
    eye_band_mm: float = spec(range=POS)
    eye_corner_band_mm: float = spec(range=POS)
    eye_close_mm: float = spec(range=POS)
    eye_width_tolerance: float = spec(range=(0.01, None))
    eye_redness: float = spec(range=(0.0, None))
    eye_redness_medial: float = spec(range=(0.0, None))
    mouth_margin_mm: float = spec(range=POS)
    lip_darkness: float = spec(range=POS)
    midline_mm: float = spec(range=POS)
    mouth_width_tolerance: float = spec(range=(0.01, None))
    mouth_width_range: tuple[float, ...] = spec(range=POS, doc="[low, high] of the mouth corners' separation / the mean shape's")
    pair_residual_mm: float = spec(range=POS)
    mouth_holes_join: bool = spec()
    corner_end_mm: float = spec(range=(0.0, None))
    anchor_weight: float = spec(range=POS)
    refit_first_round: int = spec(range=(0, None))
    accept_worse: float = spec(range=POS)
    pin_warp: bool = spec()
    max_repaired_vertices: int = spec(range=(0, None))
    hold_pins: bool = spec()
    unpin: str = spec(choices=("folding", "all"))
    pin_rings: int = spec(range=(0, None))

    def __post_init__(self):
        from ..errors import FacefitError

        if len(self.mouth_width_range) != 2 or not self.mouth_width_range[0] < self.mouth_width_range[1]:
            raise FacefitError(f"register.evidence mouth_width_range {list(self.mouth_width_range)}: give [low, high] "
                               "with low < high (the corners' separation against the mean shape's, e.g. [0.7, 1.3])")


@dataclass(frozen=True)
class ShapeEvidenceConfig(Section):
    enabled: bool = spec()
    landmarks: list = spec(doc="the detections the fit may use (a subset of shape_evidence.SHAPE_NAMES)")
    prn_pitch_deg: float = spec(range=(-45.0, 45.0))
    frankfurt_max_deg: float = spec(range=(0.0, 90.0))
    crop_mm: float = spec(range=POS)
    max_edge_mm: float = spec(range=POS)
    window_mm: float = spec(range=POS)
    min_points: int = spec(range=(1, None))
    climb_steps: int = spec(range=(0, 10))
    apex_mm: float = spec(range=POS)
    edge_mm: float = spec(range=POS)
    prominence_full_mm: float = spec(range=POS)
    ls_below_prn_mm: tuple[float, ...] = spec(range=POS)
    chord_depth_full_mm: float = spec(range=POS)
    sn_plateau_mm: float = spec(range=POS)
    sn_chord: str = spec(choices=("tangent", "front"))
    hole_margin_mm: float = spec(range=POS)
    profile_bin_mm: float = spec(range=POS)
    profile_smooth_mm: float = spec(range=POS)
    profile_max_gap_mm: float = spec(range=POS)
    profile_depth_mm: float = spec(range=POS)
    cloud_halfwidth_mm: float = spec(range=POS)
    max_offset_mm: float = spec(range=POS)
    prn_max_offset_mm: float = spec(range=POS)
    min_confidence: float = spec(range=FRACTION)


@dataclass(frozen=True)
class FitConfig:
    """Every section a fit reads, built once from a configuration dict (`fit_config(cfg)`)."""

    register: RegisterConfig
    surface: SurfaceConfig
    rigid: RigidConfig
    prior: PriorConfig
    profile: ProfileConfig
    features: FeaturesConfig
    nonrigid: NonrigidConfig
    warp: WarpConfig
    local: LocalConfig
    unfold: UnfoldConfig
    quality: QualityConfig
    evidence: EvidenceConfig
    shape_evidence: ShapeEvidenceConfig
    cleanup: CleanupConfig
    rbf: RBFConfig
    texture: object  # facefit.texture.config.TextureConfig: its cap and hair test unbinds hair ([register.local] hair_from_colour)
    hair: object = None  # facefit.register.hair_config.HairConfig ([register.hair])
    noise: object = None  # facefit.register.hair_config.NoiseConfig ([register.noise])


from .hair_config import HairConfig, NoiseConfig  # noqa: E402  (light: no numpy)

# dotted path -> class, registered in facefit.config.SECTION_CLASSES (so a bad value fails when read)
SECTIONS = {
    "register": RegisterConfig, "register.surface": SurfaceConfig, "register.rigid": RigidConfig,
    "register.prior": PriorConfig, "register.profile": ProfileConfig, "register.features": FeaturesConfig,
    "register.nonrigid": NonrigidConfig, "register.warp": WarpConfig, "register.local": LocalConfig,
    "register.unfold": UnfoldConfig, "register.quality": QualityConfig, "register.evidence": EvidenceConfig,
    "register.hair": HairConfig, "register.noise": NoiseConfig,
    "register.shape_evidence": ShapeEvidenceConfig,
    "cleanup": CleanupConfig,
    "rbf": RBFConfig,
}


# the flat [register] keys of facefit before the per-step sections: "register.<old>" -> where it is now
# (load_config names the new place instead of guessing)
MOVED_KEYS = {
    "register.prior_targets_half": "register.prior.targets_half",
    "register.prior_targets_split_seed": "register.prior.targets_split_seed",
    "register.face_min_z_frac": "register.rigid.face_min_z_frac",
    "register.face_min_y_frac": "register.rigid.face_min_y_frac",
    "register.rigid_scan_points": "register.rigid.scan_points",
    "register.rigid_template_points": "register.rigid.template_points",
    "register.rigid_coarse_points": "register.rigid.coarse_points",
    "register.rigid_coarse_scan_points": "register.rigid.coarse_scan_points",
    "register.rigid_coarse_iterations": "register.rigid.icp_iterations",
    "register.rigid_fine_iterations": "register.rigid.fine_iterations",
    "register.rigid_keep_best": "register.rigid.keep_best",
    "register.icp_trim": "register.rigid.trim",
    "register.icp_normal_deg": "register.rigid.icp_normal_deg",
    "register.inlier_mm": "register.rigid.inlier_mm",
    "register.score_normal_deg": "register.rigid.score_normal_deg",
    "register.scale_min": "register.rigid.scale_min",
    "register.scale_max": "register.rigid.scale_max",
    "register.head_extent_min_mm": "io.head_extent_min_mm",
    "register.head_extent_max_mm": "io.head_extent_max_mm",
    "register.use_fpfh": "register.rigid.use_fpfh",
    "register.fpfh_voxel_mm": "register.rigid.fpfh_voxel_mm",
    "register.fpfh_ransac_iterations": "register.rigid.fpfh_ransac_iterations",
    "register.rigid_tip_neighbours": "register.rigid.tip_neighbours",
    "register.rigid_tip_candidates": "register.rigid.tip_candidates",
    "register.rigid_tip_separation_mm": "register.rigid.tip_separation_mm",
    "register.rigid_tip_radius_mm": "register.rigid.tip_radius_mm",
    "register.rigid_rolls": "register.rigid.rolls",
    "register.rigid_wide_candidates": "register.rigid.wide_candidates",
    "register.rigid_wide_rolls": "register.rigid.wide_rolls",
    "register.rigid_cascade_score": "register.rigid.cascade_score",
    "register.rigid_cascade_ambiguity": "register.rigid.cascade_ambiguity",
    "register.rigid_wide_starts": "register.rigid.wide_starts",
    "register.rigid_first_points": "register.rigid.first_points",
    "register.rigid_grid_mm": "register.rigid.grid_mm",
    "register.rigid_query_workers": "register.rigid.query_workers",
    "register.rigid_batch_iterations": "register.rigid.batch_iterations",
    "register.rigid_batch_keep": "register.rigid.batch_keep",
    "register.rigid_batch_max_mm": "register.rigid.batch_max_mm",
    "register.rigid_refine_points": "register.rigid.refine_points",
    "register.rigid_fine_trim": "register.rigid.fine_trim",
    "register.rigid_fine_max_mm": "register.rigid.fine_max_mm",
    "register.rigid_side_weight": "register.rigid.side_weight",
    "register.rigid_side_band_mm": "register.rigid.side_band_mm",
    "register.rigid_fallback_score": "register.rigid.fallback_score",
    "register.rigid_extra_starts": "register.rigid.extra_starts",
    "register.rigid_head_points": "register.rigid.head_points",
    "register.rigid_coverage_mm": "register.rigid.coverage_mm",
    "register.rigid_coverage_weight": "register.rigid.coverage_weight",
    "register.rigid_min_score": "register.rigid.min_score",
    "register.rigid_alternatives": "register.rigid.alternatives",
    "register.affine_min_spread": "register.warp.affine_min_spread",
    "register.snap_min_separation_mm": "register.features.snap_min_separation_mm",
    "register.snap_max_mm": "register.features.snap_max_mm",
    "register.prn_refine_mm": "register.features.prn_refine_mm",
    "register.nonrigid_alphas": "register.nonrigid.alphas",
    "register.nonrigid_max_mm": "register.nonrigid.max_mm",
    "register.nonrigid_inner": "register.nonrigid.inner",
    "register.nonrigid_cg_iterations": "register.nonrigid.cg_iterations",
    "register.affine_iterations": "register.nonrigid.affine_iterations",
    "register.affine_max_mm": "register.nonrigid.affine_max_mm",
    "register.affine_reg": "register.nonrigid.affine_reg",
    "register.symmetric_weight": "register.nonrigid.symmetric_weight",
    "register.symmetric_points": "register.nonrigid.symmetric_points",
    "register.anchor_weight": "register.nonrigid.anchor_weight",
    "register.refine_after_rbf": "register.nonrigid.refine_after_rbf",
    "register.bind_max_mm": "register.local.bind_max_mm",
    "register.bind_normal_deg": "register.surface.bind_normal_deg",
    "register.bind_rim_spacings": "register.surface.rim_spacings",
    "register.normal_scale_mm": "register.surface.normal_scale_mm",
    "register.rigid_normal_scale_mm": "register.surface.rigid_normal_scale_mm",
    "register.foldover_ring": "register.local.foldover_rings",
    "register.foldover_passes": "register.local.foldover_passes",
    "register.unfold_area_fraction": "register.unfold.area_fraction",
    "register.unfold_max_passes": "register.unfold.max_passes",
    "register.unfold_step_edges": "register.unfold.step_edges",
    "register.unfold_reach_edges": "register.unfold.reach_edges",
    "register.unfold_given_reach_edges": "register.unfold.given_reach_edges",
    "register.landmark_observed_mm": "register.quality.landmark_observed_mm",
    "register.confidence_face_bound": "register.quality.eyes_bound_full",
    "register.confidence_ambiguity": "register.quality.ambiguity",
    "register.prior_enabled": "register.prior.enabled",
    "register.prior_folders": "register.prior.folders",
    "register.prior_components": "register.prior.components",
    "register.prior_energy": "register.prior.energy",
    "register.prior_lambdas": "register.prior.lambdas",
    "register.prior_max_mm": "register.prior.max_mm",
    "register.prior_coarse_spacing_mm": "register.prior.coarse_spacing_mm",
    "register.prior_coverage_mm": "register.prior.coverage_mm",
    "register.prior_coverage_full": "register.prior.coverage_full",
    "register.prior_coverage_partial": "register.prior.coverage_partial",
    "register.prior_inner": "register.prior.inner",
    "register.prior_point_weight": "register.prior.point_weight",
    "register.prior_vertices": "register.prior.vertices",
    "register.prior_refine": "register.prior.refine",
    "register.prior_anchor_weight": "register.prior.anchor_weight",
    "register.prior_symmetric_weights": "register.prior.symmetric_weights",
    "register.prior_symmetric_points": "register.prior.symmetric_points",
    "register.prior_ear_weight": "register.prior.ear_weight",
    "register.prior_joint_similarity": "register.prior.joint_similarity",
    "register.prior_remove_similarity": "register.prior.remove_similarity",
    "register.prior_scale_step_max": "register.prior.scale_step_max",
    "register.prior_rotation_step_max_deg": "register.prior.rotation_step_max_deg",
    "register.profile_enabled": "register.profile.enabled",
    "register.profile_passes": "register.profile.passes",
    "register.profile_bin_mm": "register.profile.bin_mm",
    "register.profile_smooth_mm": "register.profile.smooth_mm",
    "register.profile_max_gap_mm": "register.profile.max_gap_mm",
    "register.profile_margin_mm": "register.profile.margin_mm",
    "register.profile_depth_mm": "register.profile.depth_mm",
    "register.profile_cloud_halfwidth_mm": "register.profile.cloud_halfwidth_mm",
    "register.profile_prn_window_mm": "register.profile.prn_window_mm",
    "register.profile_notch_mm": "register.profile.notch_mm",
    "register.profile_notch_min_mm": "register.profile.notch_min_mm",
    "register.profile_sto_below_prn_mm": "register.profile.sto_below_prn_mm",
    "register.profile_sto_candidates": "register.profile.sto_candidates",
    "register.profile_sto_separation_mm": "register.profile.sto_separation_mm",
    "register.profile_sto_other_min_mm": "register.profile.sto_other_min_mm",
    "register.profile_pg_enabled": "register.profile.pg_enabled",
    "register.profile_pg_below_sto_mm": "register.profile.pg_below_sto_mm",
    "register.profile_pg_fold_mm": "register.profile.pg_fold_mm",
    "register.profile_pg_bulge_mm": "register.profile.pg_bulge_mm",
    "register.profile_margin_below_mm": "register.profile.margin_below_mm",
    "register.profile_refit_mm": "register.profile.refit_mm",
    "register.profile_refit_first_round": "register.profile.refit_first_round",
    "register.profile_anchor_weight": "register.profile.anchor_weight",
    "register.profile_accept_worse": "register.profile.accept_worse",
}


def fit_config(cfg: dict) -> FitConfig:
    """The FitConfig of a configuration dict (load_config()'s)."""
    from ..config import section
    from ..texture.config import TextureConfig

    fields = {path.split(".")[-1]: section(cfg, path, cls) for path, cls in SECTIONS.items()}
    fields["texture"] = section(cfg, "texture", TextureConfig)
    return FitConfig(**fields)
