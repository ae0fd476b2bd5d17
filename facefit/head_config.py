"""Typed sections for the MakeHuman assets and the generic head: [assets], [generic], [annotation]
(light: no numpy)."""
from __future__ import annotations

from dataclasses import dataclass

from .config import Section, spec


@dataclass(frozen=True)
class AssetsConfig(Section):
    """[assets]: the PyPI wheel that carries MakeHuman's CC0 data."""

    wheel: str = spec()
    wheel_file: str = spec()
    wheel_sha256: str = spec()
    data_prefix: str = spec()
    data_members: tuple[str, ...] = spec()
    makehuman_unit_mm: float = spec(range=(1e-6, None))


@dataclass(frozen=True)
class GenericConfig(Section):
    """[generic]: how the generic head is cut from the MakeHuman body."""

    neck_cut_y: float = spec()
    neck_cut_tilt_deg: float = spec(range=(-89.0, 89.0))
    close_openings: bool = spec()


@dataclass(frozen=True)
class AnnotationConfig(Section):
    """[annotation]: tools/annotate_generic.py's rules for the generic head's annotation files."""

    nasion_above_se_mm: float = spec(range=(0.0, None))
    pogonion_below_li_mm: float = spec(range=(0.0, None))
    alar_target: str = spec()
    alar_base_fraction: float = spec(range=(0.0, 1.0))
    ear_target: str = spec()
    outline_jaw_tolerance_mm: float = spec(range=(0.0, None))
    lash_root_mm: float = spec(range=(0.0, None))
    orbitale_below_pi: float = spec(range=(0.0, 1.0))
    mf_x_of_en: float = spec(range=(0.0, 1.0))
    mf_above_en_mm: float = spec()
    region_thresholds: dict = spec(doc="{region: fraction of its targets' largest move}")
    region_below_gn_mm: float = spec()
    brow_threshold: float = spec(range=(0.0, 1.0))
    brow_slab_mm: float = spec(range=(0.0, None))
    brow_max_above_ps_mm: float = spec(range=(0.0, None))
    brow_percentiles: tuple[float, ...] = spec(range=(0.0, 100.0))
    lip_slab_mm: float = spec(range=(0.0, None))
    ear_threshold: float = spec(range=(0.0, 1.0))
    zygion_front_of_t_mm: float = spec()
    zygion_below_or_mm: float = spec()
    zygion_above_or_mm: float = spec()
    gonion_normal: tuple[float, ...] = spec()
    gonion_max_front_of_t_mm: float = spec()
    glabella_above_n_mm: tuple[float, ...] = spec()
    glabella_above_brows_mm: float = spec()
    brow_height_mm: tuple[float, ...] = spec(range=(0.0, None))
    brow_above_lid_mm: float = spec()
    eyes_above_brow_mm: float = spec()
    eyes_below_or_mm: float = spec()
    eyes_lateral_of_ex_mm: float = spec()
    chin_lateral_of_ch_mm: float = spec()
    chin_above_sl_mm: float = spec()
    chin_below_gn_mm: float = spec()
    chin_behind_gn_mm: float = spec()
    outline_front_of_t_mm: float = spec()
    outline_top_deg: float = spec(range=(-90.0, 90.0))
    outline_slab_deg: float = spec(range=(0.0, 90.0))
    ear_box_points: dict = spec(doc="{name: [fraction back->front, fraction bottom->top]}")
