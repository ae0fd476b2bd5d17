"""Typed sections of the pipeline's configuration: [pipeline], [demo] (light: no numpy)."""
from __future__ import annotations

from dataclasses import dataclass

from ..config import Section, spec


@dataclass(frozen=True)
class PipelineConfig(Section):
    """[pipeline]: executors and the per-scan claims of batch stages."""

    dask_connect_timeout_s: float = spec(range=(0.1, None))
    workers: int = spec(range=(0, None), doc="0: every CPU this process may use")
    claim_stale_s: float = spec(range=(1.0, None), doc="a claim from another machine older than this is taken over")


@dataclass(frozen=True)
class DemoConfig(Section):
    """[demo]: `facefit demo`."""

    n_subjects: int = spec(range=(1, None))
    n_pictures: int = spec(range=(0, None))
    picture_size: int = spec(range=(32, 4096))
    n_textured_pictures: int = spec(range=(0, None), doc="textured fits in textured_heads.png")
    morph_frames: int = spec(range=(2, 100), doc="frames of the demo's morph")
    edit_measurement: str = spec(doc="the measurement of the demo's edited person")
    edit_factor: float = spec(range=(0.5, 2.0), doc="the edited measurement is scaled by this")
