"""What a user must see on the screen about their input, not only in report.json: landmark names the
model does not know, given landmarks dropped for lying off the scan surface. (`facefit fit` prints
these lines on stderr; `register` keeps them in each fit's report.)"""
from __future__ import annotations


def input_warnings(report: dict) -> list[str]:
    """One line per problem with the given landmarks in a fit's report: unknown names (ignored) and
    landmarks dropped for lying farther than [register] landmark_max_off_mm from the scan."""
    out = []
    unknown = list(report.get("landmarks_unknown") or [])
    if unknown:
        shown = ", ".join(unknown[:8]) + (f" and {len(unknown) - 8} more" if len(unknown) > 8 else "")
        out.append(f"{len(unknown)} landmark name(s) the model does not have were ignored: {shown} "
                   "(use the Farkas names, e.g. prn, en_l, or the model's feature-point names)")
    dropped = dict(report.get("landmarks_dropped_off_surface") or {})
    for name, mm in sorted(dropped.items(), key=lambda kv: -kv[1]):
        out.append(f"landmark {name} was dropped: it lies {mm:.1f} mm off the scan surface "
                   "(a hole, or a point in another frame or units)")
    return out
