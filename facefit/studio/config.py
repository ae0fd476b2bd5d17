"""The [studio] and [view] configuration sections (a light module: no numpy)."""
from __future__ import annotations

from dataclasses import dataclass

from ..config import Section, spec


@dataclass(frozen=True)
class StudioConfig(Section):
    """[studio]: the slider window of `facefit studio`. Values in facefit/data/default.toml."""

    window_width: int = spec(range=(320, 8192), doc="window width in pixels")
    window_height: int = spec(range=(240, 8192), doc="window height in pixels")
    panel_width_em: float = spec(range=(10.0, 80.0), doc="width of the slider panel in font heights")
    screenshot_width: int = spec(range=(64, 8192), doc="width of a --screenshot picture (the button captures the 3D view as shown)")
    screenshot_height: int = spec(range=(64, 8192), doc="height of a --screenshot picture")
    background: tuple[float, ...] = spec(range=(0.0, 1.0), doc="RGBA background colour of the 3D view, each in [0, 1]")
    head_colour: tuple[float, ...] = spec(range=(0.0, 1.0), doc="RGB colour of an untextured head, each in [0, 1]")
    settle_seconds: float = spec(range=(0.0, 10.0), doc="after this long without a slider move the exact (refined) head "
                                 "replaces the fast preview shown while dragging; 0: every move exact")
    grey_texture_size: int = spec(range=(1, 4096), doc="pixels of the plain grey texture an untextured head is saved with")
    screenshot_zoom: float = spec(range=(0.05, 5.0), doc="Open3D view zoom of a --screenshot picture (smaller: closer)")
    camera_fov_deg: float = spec(range=(5.0, 120.0), doc="vertical field of view of the camera")
    camera_distance_mm: float = spec(range=(100.0, 5000.0), doc="distance of the camera from the head's centre")
    view: str = spec(choices=("front", "three_quarter", "three_quarter_right", "left", "right"),
                     doc="direction the camera looks at the head from at start and in screenshots")


@dataclass(frozen=True)
class ViewConfig(Section):
    """[view]: the inspection viewer `facefit view`. Values in facefit/data/default.toml."""

    window_width: int = spec(range=(320, 8192), doc="window width in pixels")
    window_height: int = spec(range=(240, 8192), doc="window height in pixels")
    screenshot_width: int = spec(range=(64, 8192), doc="width of a --screenshot picture")
    screenshot_height: int = spec(range=(64, 8192), doc="height of a --screenshot picture")
    background: tuple[float, ...] = spec(range=(0.0, 1.0), doc="RGB background colour, each in [0, 1]")
    landmark_radius_mm: float = spec(range=(0.1, 20.0), doc="radius of the spheres drawn at the landmarks")
    landmark_colour: tuple[float, ...] = spec(range=(0.0, 1.0), doc="RGB colour of the landmark spheres")
    bound_colour: tuple[float, ...] = spec(range=(0.0, 1.0), doc="RGB colour of fit vertices bound to the scan")
    unbound_colour: tuple[float, ...] = spec(range=(0.0, 1.0), doc="RGB colour of fit vertices the fit did not bind (filled by the prior)")
    scan_colour: tuple[float, ...] = spec(range=(0.0, 1.0), doc="RGB colour of a scan without texture or vertex colours")
    head_colour: tuple[float, ...] = spec(range=(0.0, 1.0), doc="RGB colour of a head without texture or colours")
    zoom: float = spec(range=(0.05, 5.0), doc="Open3D view zoom (smaller: closer)")
    point_size: float = spec(range=(1.0, 20.0), doc="pixels of a drawn scan point (a scan over its fit is drawn as points)")
    view: str = spec(choices=("front", "three_quarter", "three_quarter_right", "left", "right"),
                     doc="direction the camera looks from at start and in screenshots")
