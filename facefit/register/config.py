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
    tip_neighbours: int = spec(range=(2, None))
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
    face_bound: float = spec(range=FRACTION)
    rigid_score: float = spec(range=FRACTION)
    ambiguity: float = spec(range=POS)
    residual_mm: float = spec(range=POS)
    penalty: float = spec(range=FRACTION)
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
    cleanup: CleanupConfig
    rbf: RBFConfig


# dotted path -> class, registered in facefit.config.SECTION_CLASSES (so a bad value fails when read)
SECTIONS = {
    "register": RegisterConfig, "register.surface": SurfaceConfig, "register.rigid": RigidConfig,
    "register.prior": PriorConfig, "register.profile": ProfileConfig, "register.features": FeaturesConfig,
    "register.nonrigid": NonrigidConfig, "register.warp": WarpConfig, "register.local": LocalConfig,
    "register.unfold": UnfoldConfig, "register.quality": QualityConfig, "cleanup": CleanupConfig,
    "rbf": RBFConfig,
}


def fit_config(cfg: dict) -> FitConfig:
    """The FitConfig of a configuration dict (load_config()'s)."""
    from ..config import section

    fields = {path.split(".")[-1]: section(cfg, path, cls) for path, cls in SECTIONS.items()}
    return FitConfig(**fields)
