"""Length units of scans and landmark files: names, scale factors, detection from a head's size.

The one head-size check of the toolkit: a scan is head-sized when its robust extent (robust_extent)
lies within [io] head_extent_min_mm .. head_extent_max_mm. Reading a scan detects or checks its units
with it, and fit_scan checks its (cleaned) scan with check_extent_matches(points, "mm")."""
from __future__ import annotations

import numpy as np

from ..config import load_config
from ..errors import FacefitError

# millimetres per unit
UNIT_SCALE_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


def check_units(units: str, what: str = "units") -> str:
    """The unit name, checked against mm|cm|m."""
    if units not in UNIT_SCALE_MM:
        raise FacefitError(f"{what} {units!r} is not known: use one of mm, cm, m")
    return units


def robust_extent(points: np.ndarray) -> float:
    """The largest axis extent between the low and high percentiles of (n, 3) points
    (a few stray points do not change it)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    q = float(load_config()["io"]["extent_percentile"])
    lo, hi = np.percentile(points, [q, 100.0 - q], axis=0)
    return float(np.max(hi - lo))


def head_extent_range_mm() -> tuple[float, float]:
    """[io] (head_extent_min_mm, head_extent_max_mm): the extents a head or face scan can have."""
    cfg = load_config()["io"]
    return float(cfg["head_extent_min_mm"]), float(cfg["head_extent_max_mm"])


def units_from_extent(extent: float) -> str | None:
    """The unit in which a head/face of this extent is head-sized, or None."""
    lo, hi = head_extent_range_mm()
    for name, scale in UNIT_SCALE_MM.items():
        if lo <= extent * scale <= hi:
            return name
    return None


def detect_units(points: np.ndarray) -> str:
    """'mm' | 'cm' | 'm': the unit in which (n, 3) points have the size of a head or face scan.

    Raises FacefitError when no unit makes them head-sized.
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) == 0:
        raise FacefitError("no points to detect units from: give a non-empty scan")
    extent = robust_extent(points)
    units = units_from_extent(extent)
    if units is None:
        lo, hi = head_extent_range_mm()
        raise FacefitError(
            f"scan is {extent:.4g} across: not head-sized in mm, cm or m (a head or face is {lo:g}-{hi:g} mm); "
            "pass --units mm|cm|m if it really is a head"
        )
    return units


def check_extent_matches(points: np.ndarray, units: str) -> None:
    """Raise FacefitError when (n, 3) points given in `units` are not head-sized (say which unit fits)."""
    extent = robust_extent(points)
    lo, hi = head_extent_range_mm()
    if lo <= extent * UNIT_SCALE_MM[units] <= hi:
        return
    fits = units_from_extent(extent)
    if fits is not None:
        raise FacefitError(
            f"scan is {extent:.4g} across: that is a head in {_unit_word(fits)}, not {units}; pass --units {fits}"
        )
    raise FacefitError(
        f"scan is {extent:.4g} {units} across ({extent * UNIT_SCALE_MM[units]:.4g} mm): not a head or face "
        f"({lo:g}-{hi:g} mm); check the file or its units"
    )


def _unit_word(units: str) -> str:
    return {"mm": "millimetres", "cm": "centimetres", "m": "metres"}[units]
