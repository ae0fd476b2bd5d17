"""Typed sections of the simulation: [synth], [synth.slider_sd], [scanner], [scanner.structured_light]
(light: no numpy).

A new [synth] key needs a field here too (load_config refuses a key that a section class lacks).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..config import Section, _check_value, spec
from ..errors import FacefitError

RGB = tuple[float, ...]


@dataclass(frozen=True)
class SynthConfig(Section):
    """[synth]: the simulated population and its albedo."""

    young_years: float = spec(range=(0.0, 150.0))
    old_years: float = spec(range=(0.0, 150.0))
    age_range_years: tuple[float, ...] = spec(range=(0.0, 150.0))
    age_mean_years: float = spec(range=(0.0, 150.0))
    age_sd_years: float = spec(range=(0.0, None))
    gender_sd: float = spec(range=(0.0, 0.5))
    race_concentration: float = spec(range=(1e-6, None))
    muscle_sd: float = spec(range=(0.0, None))
    weight_sd: float = spec(range=(0.0, None))
    folders: tuple[str, ...] = spec()
    exclude: tuple[str, ...] = spec()
    slider_max: float = spec(range=(0.0, 1.0))
    shape_target_prob: float = spec(range=(0.0, 1.0))
    shape_target_max: float = spec(range=(0.0, 1.0))
    free_form_bumps: int = spec(range=(0, None))
    free_form_sd_mm: float = spec(range=(0.0, None))
    free_form_sigma_mm: tuple[float, ...] = spec(range=(0.0, None))
    free_form_amplitude_mm: tuple[float, ...] = spec(range=(0.0, None))
    targets_half: str = spec(choices=("all", "a", "b"))
    targets_split_seed: int = spec(range=(0, None))
    cap_colors: tuple[RGB, ...] = spec(range=(0.0, 1.0))
    cap_front_mm: tuple[float, ...] = spec()
    cap_tilt_deg: tuple[float, ...] = spec(range=(-90.0, 90.0))
    hair_band_mm: tuple[float, ...] = spec(range=(0.0, None))
    hair_volume_share: float = spec(range=(0.0, 1.0))
    hair_volume_mm: tuple[float, ...] = spec(range=(0.0, 100.0))
    hair_volume_ramp_mm: tuple[float, ...] = spec(range=(1.0, 200.0))
    hair_volume_colors: tuple[RGB, ...] = spec(range=(0.0, 1.0))
    hair_volume_clumps: float = spec(range=(0.0, 0.9))
    hair_volume_ear_clear_mm: float = spec(range=(0.0, 100.0))
    albedo_size: int = spec(range=(16, 8192))
    albedo_size_low: int = spec(range=(16, 8192))
    albedo_below_eyes_mm: float = spec(range=(0.0, None))
    skin_light: RGB = spec(range=(0.0, 1.0))
    skin_dark: RGB = spec(range=(0.0, 1.0))
    skin_variation: float = spec(range=(0.0, 1.0))
    lip_tint: RGB = spec(range=(0.0, 1.0))
    lip_region: str = spec(choices=("vermilion", "makehuman_mask"))
    lip_edge_mm: float = spec(range=(0.01, 10.0))
    lip_ridge_step_mm: float = spec(range=(0.01, 1.0))
    lip_ridge_sigma_mm: float = spec(range=(0.05, 5.0))
    lip_ridge_window_mm: tuple[float, ...] = spec(range=(0.0, 20.0))
    lip_ridge_slit_clearance_mm: float = spec(range=(0.0, 10.0))
    lip_ridge_corner_mm: float = spec(range=(0.0, 20.0))
    lip_line_smooth_mm: float = spec(range=(0.0, 20.0))
    lip_mask_edges: tuple[float, ...] = spec(range=(0.0, 1.0))
    eyelid_tint: RGB = spec(range=(0.0, 1.0))
    caruncle_tint: RGB = spec(range=(0.0, 1.0))
    caruncle_edge_mm: float = spec(range=(0.0, 10.0))
    brow_height_mm: float = spec()
    brow_half_width_mm: float = spec(range=(0.0, None))
    brow_thickness_mm: float = spec(range=(0.0, None))
    eye_white: RGB = spec(range=(0.0, 1.0))


@dataclass(frozen=True)
class SliderSdConfig(Section):
    """[synth.slider_sd]: standard deviation of the signed sliders: `default`, then per folder or per
    slider name (any key; each a number in [0, 1])."""

    default: float = spec(range=(0.0, 1.0))
    by_name: dict = spec(doc="{folder or slider name: sd}")

    @classmethod
    def from_dict(cls, values: dict, where: str) -> SliderSdConfig:
        if "default" not in values:
            raise FacefitError(f"section [{where}] lacks default: add it (see the default configuration)")
        meta = {"range": (0.0, 1.0)}
        by_name = {k: _check_value(v, float, f"{where}.{k}", meta) for k, v in values.items() if k != "default"}
        return cls(default=_check_value(values["default"], float, f"{where}.default", meta), by_name=by_name)

    def sd(self, folder: str, slider: str) -> float:
        """The sd of one slider: its own entry, else its folder's, else the default."""
        return self.by_name.get(slider, self.by_name.get(folder, self.default))

    def to_dict(self) -> dict:
        return {"default": self.default, **self.by_name}


@dataclass(frozen=True)
class StructuredLightConfig(Section):
    """[scanner.structured_light]: pinhole cameras with a projector beside each; the fault and pose
    keys override [scanner]'s."""

    views_yaw_deg: tuple[float, ...] = spec(range=(-180.0, 180.0))
    distance_mm: float = spec(range=(1.0, None))
    aim_below_eyes_mm: float = spec()
    field_mm: float = spec(range=(1.0, None))
    rows: int = spec(range=(2, None))
    columns: int = spec(range=(2, None))
    rows_low: int = spec(range=(2, None))
    columns_low: int = spec(range=(2, None))
    baseline_mm: float = spec()
    camera_min_cos: float = spec(range=(-1.0, 1.0))
    grazing_cos: tuple[float, ...] = spec(range=(0.0, 1.0))
    depth_noise_mm: tuple[float, ...] = spec(range=(0.0, None))
    max_edge_spacings: float = spec(range=(0.0, None))
    tilt_deg: float = spec(range=(0.0, 180.0))
    yaw_deg: float = spec(range=(0.0, 180.0))


@dataclass(frozen=True)
class ScannerConfig(Section):
    """[scanner]: the Cyberware-like cylindrical scanner and the faults both scanners share."""

    kind: str = spec(choices=("cylindrical", "structured-light"))
    columns: int = spec(range=(3, None))
    rows: int = spec(range=(2, None))
    columns_low: int = spec(range=(3, None))
    rows_low: int = spec(range=(2, None))
    top_above_eyes_mm: float = spec()
    bottom_below_eyes_mm: float = spec()
    radius_mm: float = spec(range=(1.0, None))
    scene_margin_mm: float = spec(range=(0.0, None))
    depth_noise_mm: tuple[float, ...] = spec(range=(0.0, None))
    grazing_cos: tuple[float, ...] = spec(range=(0.0, 1.0))
    camera_elevation_deg: float = spec(range=(-89.0, 89.0))
    camera_min_cos: float = spec(range=(-1.0, 1.0))
    hair_dropout: float = spec(range=(0.0, 1.0))
    cap_back_dropout: float = spec(range=(0.0, 1.0))
    hair_volume_dropout: float = spec(range=(0.0, 1.0))
    hair_roughness_mm: tuple[float, ...] = spec(range=(0.0, 20.0))
    patch_cells: int = spec(range=(1, None))
    max_edge_spacings: float = spec(range=(0.0, None))
    tilt_deg: float = spec(range=(0.0, 180.0))
    yaw_deg: float = spec(range=(0.0, 180.0))
    pose: str = spec(choices=("any", "upright"))
    translation_mm: float = spec(range=(0.0, None))
    light_ambient: float = spec(range=(0.0, 1.0))
    light_diffuse: float = spec(range=(0.0, 1.0))
    color_noise: float = spec(range=(0.0, 1.0))
    lip_line_shade: float = spec(range=(0.0, 1.0))

    def for_kind(self, kind: str, structured_light: StructuredLightConfig) -> ScannerConfig:
        """This section with the structured-light keys laid over it (kind "structured-light")."""
        if kind == "cylindrical":
            return self
        shared = {f.name for f in dataclasses.fields(self)}
        return dataclasses.replace(self, **{k: v for k, v in structured_light.to_dict().items() if k in shared})
