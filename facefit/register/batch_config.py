"""Typed sections of the database-wide registration: [register_batch], [bench_register] (light: no numpy)."""
from __future__ import annotations

from dataclasses import dataclass

from ..config import Section, spec
from .config import METHODS  # noqa: F401 - the commands' --method choices

UNITS = ("auto", "mm", "cm", "m")     # io.read_scan's units


@dataclass(frozen=True)
class RegisterBatchConfig(Section):
    """[register_batch]: `facefit register DB`."""

    workers: int = spec(range=(1, None))
    landmark_files: tuple[str, ...] = spec()
    key_sections: tuple[str, ...] = spec()


@dataclass(frozen=True)
class BenchRegisterConfig(Section):
    """[bench_register]: tools/bench_register.py."""

    coverage_mm: float = spec(range=(0.0, None))
    given_max_off_mm: float = spec(range=(0.0, None))
    failure_landmark_mm: float = spec(range=(0.0, None))
    figure_size: int = spec(range=(32, 4096))
    peer_distance_mm: float = spec(range=(0.0, None))
    peer_use_faces: bool = spec()
    peer_eps: float = spec(range=(0.0, None))
    peer_steps: tuple[tuple[float, ...], ...] = spec(doc="[smoothness, landmark weight, normal weight, iterations]")
