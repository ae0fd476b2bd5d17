"""[register.evidence]: feature points from the scan's own colour image (register/evidence.py), as a
typed frozen section (no numpy: load_config imports it to check a user's file)."""
from __future__ import annotations

from dataclasses import dataclass

from ..config import Section, spec

POS = (0.0, None)
FRACTION = (0.0, 1.0)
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
    eye_close_mm: float = spec(range=POS)
    eye_width_tolerance: float = spec(range=(0.01, None))
    mouth_margin_mm: float = spec(range=POS)
    lip_darkness: float = spec(range=POS)
    midline_mm: float = spec(range=POS)
    mouth_width_tolerance: float = spec(range=(0.01, None))
    anchor_weight: float = spec(range=POS)
    refit_first_round: int = spec(range=(0, None))
    accept_worse: float = spec(range=POS)
