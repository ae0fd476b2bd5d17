"""The [model] configuration section (light: no numpy)."""
from __future__ import annotations

from dataclasses import dataclass

from ..config import Section, spec


@dataclass(frozen=True)
class ModelConfig(Section):
    regions: tuple[str, ...] = spec(doc="feature regions of the generic head that get a PCA")
    tau: float = spec(range=(0.5, 1.0), doc="share of each region's variance the eigenmeshes keep")
    min_fits: int = spec(range=(3, None), doc="fewest usable fits a model is built from")
    min_confidence: float = spec(range=(0.0, 1.0), doc="fits whose report confidence is below this are left out")
    rbf_kernel: str = spec(choices=("multiquadric", "inverse_multiquadric", "gaussian", "thin_plate", "biharmonic"))
    rbf_smoothing: float = spec(range=(0.0, None))
    beta_fraction: float = spec(range=(0.0, 1.0), doc="Eq. 13's beta as a fraction of the head's bbox diagonal")
    blend_cutoff: float = spec(range=(0.0, 0.5), doc="blend weights below this become 0 (tapered)")
    range_margin: float = spec(range=(0.0, 10.0), doc="requests beyond the database range by more than this share of it are refused")
    refine: bool = spec()
    refine_other_regions: bool = spec()
    refine_other_prior_factor: float = spec(range=(0.0, None))
    refine_iterations: int = spec(range=(0, 50))
    refine_keep_weight: float = spec(range=(0.0, None))
    refine_request_weight: float = spec(range=(1.0, None))
    refine_prior_weight: float = spec(range=(0.0, None))
    refine_mahalanobis_quantile: float = spec(range=(0.5, 0.999999))
    refine_tolerance: float = spec(range=(0.0, 1.0))
    tangential_method: str = spec(choices=("geodesic", "normal_section", "graph"))
    export_sd: float = spec(range=(0.0, 10.0))
    export_components: int = spec(range=(1, 20))
