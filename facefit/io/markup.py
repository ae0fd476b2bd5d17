"""Landmarks from a 68-point face markup (the iBUG 68 points of 2D face alignment, in menpo's LJSON
order, as shared/real-scans/james carries them) under the Farkas names facefit uses, where the two
definitions agree; the other markup points (eyebrows, jaw contour, nose bridge) have no Farkas twin."""
from __future__ import annotations

import numpy as np

# james.ljson (menpo's order of the iBUG 68 markup) -> Farkas names, where the definitions agree:
# the markup's corners and lip midpoints are those of the Farkas points; the nose tip is Farkas'
# pronasale (on james where the surface faces forward in the Frankfurt horizontal: 0.75 mm from the
# scan's apex along forward); the nose base's median point is a 2D-alignment point close to sn. The
# chin's lowest contour point is NOT the project's gn (docs/registration_ood.md, "The nose tip's and
# the chin's definitions"): kept to show the gap, measured like with like by tools/bench_ood.py. The
# eye groups' sides are decided from the geometry.
MARKUP_MATCH = {
    "prn": ("nose tip (menpo 37, iBUG 30): Farkas' pronasale, the front-most point in the Frankfurt horizontal", [37]),
    "sn": ("nose base, median point (menpo 40, iBUG 33)", [40]),
    "ls": ("upper lip, outer contour, median (menpo 51, iBUG 51)", [51]),
    "li": ("lower lip, outer contour, median (menpo 57, iBUG 57)", [57]),
    "sto": ("mean of the inner lip midpoints (menpo 62 and 66)", [62, 66]),
    "gn": ("chin contour's lowest point (menpo 8, iBUG 8): not the project's gn. A 2D outline point on the chin's lower "
           "border seen from the front (Farkas' gn is that border's lowest point); the project's gn is the chin's most "
           "anterior-inferior point, the apex 45 degrees below forward: on james 10 mm apart on the scan itself", [8]),
}
MOUTH_CORNERS = (48, 54)   # outer mouth corners (iBUG 48, 54): cheilion
EYE_GROUPS = (range(17, 23), range(23, 29))  # menpo's leye, reye: 6 points each, corners at 0 and 3


def markup_landmarks(points: np.ndarray) -> tuple[dict, dict]:
    """({Farkas name: (3,)}, {name: how it was matched}) from the 68 james markup points (68, 3),
    menpo's order. The eyes' sides: the subject's left is up x forward, with up from the mouth to the
    eyes and forward towards the nose tip, in front of the eye-mouth plane."""
    eyes = [points[list(g)] for g in EYE_GROUPS]
    mouth = points[48:68].mean(0)
    eye_mid = (eyes[0].mean(0) + eyes[1].mean(0)) / 2
    up = eye_mid - mouth
    across = eyes[0].mean(0) - eyes[1].mean(0)
    fwd = np.cross(across, up)
    if (points[37] - (eye_mid + mouth) / 2) @ fwd < 0:
        fwd = -fwd
    left = np.cross(up, fwd)
    out, how = {}, {}
    for name, (desc, ids) in MARKUP_MATCH.items():
        out[name] = points[ids].mean(0)
        how[name] = desc
    for g, e in zip(EYE_GROUPS, eyes):
        side = "l" if (e.mean(0) - eye_mid) @ left > 0 else "r"
        corners = [0, 3]
        inner = min(corners, key=lambda k: np.linalg.norm(e[k] - eye_mid))
        outer = 3 - inner
        out[f"en_{side}"], out[f"ex_{side}"] = e[inner], e[outer]
        how[f"en_{side}"] = f"inner eye corner (menpo {g[inner]})"
        how[f"ex_{side}"] = f"outer eye corner (menpo {g[outer]})"
    for i in MOUTH_CORNERS:
        side = "l" if (points[i] - mouth) @ left > 0 else "r"
        out[f"ch_{side}"] = points[i]
        how[f"ch_{side}"] = f"outer mouth corner (menpo {i}, iBUG {i})"
    return out, how
