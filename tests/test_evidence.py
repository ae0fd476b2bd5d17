"""Feature points from the scan's colour image (register/evidence.py), on a textured plane whose eye
fissures and lips are drawn where we know them."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

SKIN = (200, 150, 120)
LIPS = (150, 70, 70)
WHITE = (235, 235, 230)
IRIS = (60, 80, 50)
# the drawn features (mm, head frame: x the subject's left, y up)
EYE = {"l": (32.0, 0.0), "r": (-32.0, 0.0)}
EYE_HALF = (12.0, 4.0)
MOUTH, MOUTH_HALF = (0.0, -45.0), (24.0, 7.0)


def _plane(draw: bool = True, px_mm: float = 0.2):
    """A flat textured grid mesh z = 0 over x -60..60, y -70..20 (vertices (n, 3), faces, uv, texture)."""
    import cv2

    x0, x1, y0, y1 = -60.0, 60.0, -70.0, 20.0
    w, h = int((x1 - x0) / px_mm), int((y1 - y0) / px_mm)
    tex = np.zeros((h, w, 3), np.uint8)
    tex[:] = SKIN
    if draw:
        def ell(c, half, color):
            cv2.ellipse(tex, (int((c[0] - x0) / px_mm), int((y1 - c[1]) / px_mm)),
                        (int(half[0] / px_mm), int(half[1] / px_mm)), 0, 0, 360, color, -1)
        for c in EYE.values():
            ell(c, EYE_HALF, WHITE)
            ell(c, (3.5, 3.5), IRIS)
        ell(MOUTH, MOUTH_HALF, LIPS)
    gx, gy = np.meshgrid(np.linspace(x0, x1, 121), np.linspace(y0, y1, 91))
    V = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    uv = np.stack([(V[:, 0] - x0) / (x1 - x0), (V[:, 1] - y0) / (y1 - y0)], 1)
    i = np.arange(120)[None, :] + 121 * np.arange(90)[:, None]
    i = i.ravel()
    F = np.concatenate([np.stack([i, i + 1, i + 122], 1), np.stack([i, i + 122, i + 121], 1)])
    return V, F, uv, tex


def _truth() -> dict:
    out = {}
    for side, (cx, cy) in EYE.items():
        inner = cx - np.sign(cx) * EYE_HALF[0]
        out[f"en_{side}"] = np.array([inner, cy, 0.0])
        out[f"ex_{side}"] = np.array([cx + np.sign(cx) * EYE_HALF[0], cy, 0.0])
    out["ch_l"] = np.array([MOUTH[0] + MOUTH_HALF[0], MOUTH[1], 0.0])
    out["ch_r"] = np.array([MOUTH[0] - MOUTH_HALF[0], MOUTH[1], 0.0])
    out["ls"] = np.array([MOUTH[0], MOUTH[1] + MOUTH_HALF[1], 0.0])
    out["li"] = np.array([MOUTH[0], MOUTH[1] - MOUTH_HALF[1], 0.0])
    return out


@pytest.fixture(scope="module")
def evidence_cfg():
    from facefit.config import load_config, section
    from facefit.register.config import EvidenceConfig

    return section(load_config(), "register.evidence", EvidenceConfig)


def test_colour_features_find_drawn_eyes_and_lips(evidence_cfg):
    """With the prior's points 2-3 mm off, every drawn corner and lip midpoint is found within a
    millimetre, accepted, and closer to the truth than the prior."""
    from facefit.register.evidence import colour_features

    V, F, uv, tex = _plane()
    truth = _truth()
    rng = np.random.default_rng(4)
    prior = {n: p + np.r_[rng.uniform(-2.5, 2.5, 2), 0.0] for n, p in truth.items()}
    dets, img = colour_features(V, F, uv, tex, prior, evidence_cfg)
    assert img is not None and {d.name for d in dets} == set(truth)
    for d in dets:
        assert d.accepted, (d.name, d.why)
        err = np.linalg.norm(d.point - truth[d.name])
        assert err < 1.0, (d.name, err)
        assert err < np.linalg.norm(prior[d.name] - truth[d.name])
        assert 0.3 <= d.confidence <= 1.0


def test_no_texture_or_plain_skin_gives_no_accepted_point(evidence_cfg):
    from facefit.register.evidence import colour_features

    truth = _truth()
    V, F, uv, tex = _plane(draw=False)
    dets, _ = colour_features(V, F, uv, tex, truth, evidence_cfg)
    assert len(dets) == 8 and not any(d.accepted for d in dets)
    dets, img = colour_features(V, F, None, None, truth, evidence_cfg)
    assert img is None and len(dets) == 8 and not any(d.accepted for d in dets)


def test_detection_far_from_the_prior_is_refused(evidence_cfg):
    """A prior whose mouth sits 8+ mm beside the drawn lips (a wrong fit) does not take their corners."""
    from facefit.register.evidence import colour_features

    V, F, uv, tex = _plane()
    truth = _truth()
    prior = dict(truth)
    for n in ("ch_l", "ch_r", "ls", "li"):
        prior[n] = truth[n] + np.array([0.0, -8.5, 0.0])
    cfg = dataclasses.replace(evidence_cfg, seed_mm=12.0)  # let the component be found at all
    dets = {d.name: d for d in colour_features(V, F, uv, tex, prior, cfg)[0]}
    for n in ("ch_l", "ch_r", "ls", "li"):
        assert not dets[n].accepted


def test_close_mask_does_not_move_the_mask():
    """OpenCV anchors an even kernel off centre: a closing with it moved the eye fissure one pixel
    right and down (every eye corner 0.25 mm to the subject's left and low)."""
    from facefit.register.evidence import close_mask

    mask = np.zeros((30, 30), bool)
    mask[10:16, 5:25] = True
    mask[12, 14] = False  # a hole the closing fills
    for size in (3, 4, 5):
        out = close_mask(mask, size)
        rows, cols = np.nonzero(out)
        assert out[12, 14]
        assert (rows.min(), rows.max(), cols.min(), cols.max()) == (10, 15, 5, 24), size


def test_drawn_eyes_corners_are_not_shifted(evidence_cfg):
    """Both drawn eyes' corners come out where they are drawn along x and y, within 0.2 mm on average
    (under a 0.25 mm pixel; the drawing's own texel rounding leaves 0.13): no common shift of both
    eyes (the even closing kernel's was +0.38 mm in x) and no difference between left and right."""
    from facefit.register.evidence import colour_features

    V, F, uv, tex = _plane()
    truth = _truth()
    dets, _ = colour_features(V, F, uv, tex, truth, evidence_cfg)
    err = {d.name: d.point - truth[d.name] for d in dets if d.accepted and d.name[:2] in ("en", "ex")}
    assert len(err) == 4, err
    E = np.array(list(err.values()))
    assert np.all(np.abs(E[:, :2].mean(0)) < 0.2), err  # a common shift (x, y)
    assert abs(err["en_l"][0] + err["en_r"][0]) < 0.3, err  # mirrored x errors of the inner corners (0.75 with the shift)
    assert abs(err["ex_l"][0] + err["ex_r"][0]) < 0.3, err


def test_faint_caruncle_wedge_reaches_the_inner_corner(evidence_cfg):
    """A faint pink wedge (a* 1.9 above the skin) running 3 mm medially from each drawn eye's white to a
    tip: en comes over a millimetre closer to the tip with the medial redness threshold than with the
    lateral one (which stops at the white)."""
    import cv2

    from facefit.register.evidence import colour_features

    V, F, uv, tex = _plane()
    tex = tex.copy()
    truth = _truth()
    px, x0, y1 = 0.2, -60.0, 20.0
    for side, (cx, cy) in EYE.items():
        s = np.sign(cx)
        inner = cx - s * EYE_HALF[0]
        tip = inner - s * 3.0
        tri = np.array([[inner + s * 1.0, cy + 1.0], [inner + s * 1.0, cy - 1.0], [tip, cy]])
        cv2.fillPoly(tex, [np.round(np.c_[(tri[:, 0] - x0) / px, (y1 - tri[:, 1]) / px]).astype(np.int32)], (202, 148, 120))
        cv2.ellipse(tex, (int((cx - x0) / px), int((y1 - cy) / px)), (int(EYE_HALF[0] / px), int(EYE_HALF[1] / px)),
                    0, 0, 360, WHITE, -1)
        cv2.ellipse(tex, (int((cx - x0) / px), int((y1 - cy) / px)), (int(3.5 / px), int(3.5 / px)), 0, 0, 360, IRIS, -1)
        truth[f"en_{side}"] = np.array([tip, cy, 0.0])
    short = {}
    for medial in (evidence_cfg.eye_redness_medial, evidence_cfg.eye_redness):
        cfg = dataclasses.replace(evidence_cfg, eye_redness_medial=medial)
        dets, _ = colour_features(V, F, uv, tex, truth, cfg)
        short[medial] = {d.name: abs(d.point[0] - truth[d.name][0]) for d in dets if d.name.startswith("en_")}
    # the blur still leaves the wedge's last 1-1.6 mm (under 0.8 mm wide) faint; the lateral threshold stops 2.9-3.1 short
    lo, hi = short[evidence_cfg.eye_redness_medial], short[evidence_cfg.eye_redness]
    for name in ("en_l", "en_r"):
        assert lo[name] < 2.0 and lo[name] < hi[name] - 1.0, short


def test_eye_corner_far_off_the_en_ex_line_is_refused(evidence_cfg):
    """A dark streak (lashes) joined to the left eye's fissure below its outer end and reaching 1.5 mm
    beyond it: the fissure's lateral extreme lies 3 mm below the prior's en-ex line and is refused,
    not taken for ex_l; en_l and the right eye are unaffected."""
    import cv2

    from facefit.register.evidence import colour_features

    V, F, uv, tex = _plane()
    tex = tex.copy()
    truth = _truth()
    px, x0, y1 = 0.2, -60.0, 20.0
    ex = truth["ex_l"]
    a = (int((ex[0] - 4.0 - x0) / px), int((y1 - (ex[1] - 3.0)) / px))
    b = (int((ex[0] + 1.5 - x0) / px), int((y1 - (ex[1] - 3.6)) / px))
    cv2.rectangle(tex, a, b, IRIS, -1)
    cv2.line(tex, (int((ex[0] - 4.0 - x0) / px), int((y1 - ex[1] + 1.0) / px)), a, IRIS, 5)
    dets = {d.name: d for d in colour_features(V, F, uv, tex, truth, evidence_cfg)[0]}
    assert not dets["ex_l"].accepted and "en-ex line" in dets["ex_l"].why, dets["ex_l"]
    for name in ("en_l", "en_r", "ex_r"):
        assert dets[name].accepted and np.linalg.norm(dets[name].point - truth[name]) < 1.0, dets[name]


def test_mouth_corner_at_the_middle_of_a_blunt_end(evidence_cfg):
    """Lips whose colour ends in a 2.4 mm tall vertical edge at each corner (as the simulated scans'
    coarse texels end the vermilion): ch is that edge's middle, on the edge, within 0.3 mm; the mask's
    extreme pixel numpy finds first (corner_end_mm = 0) is the edge's top, over 0.7 mm high."""
    import cv2

    from facefit.register.evidence import colour_features

    V, F, uv, tex = _plane(draw=False)
    tex = tex.copy()
    px, x0, y1 = 0.2, -60.0, 20.0
    cx, cy = MOUTH
    poly = np.array([[-24, 1.2], [-8, 7], [8, 7], [24, 1.2], [24, -1.2], [8, -7], [-8, -7], [-24, -1.2]]) + [cx, cy]
    cv2.fillPoly(tex, [np.round(np.c_[(poly[:, 0] - x0) / px, (y1 - poly[:, 1]) / px]).astype(np.int32)], LIPS)
    truth = _truth()
    err = {}
    for end in (evidence_cfg.corner_end_mm, 0.0):
        dets, _ = colour_features(V, F, uv, tex, truth, dataclasses.replace(evidence_cfg, corner_end_mm=end))
        err[end] = {d.name: d.point - truth[d.name] for d in dets if d.name in ("ch_l", "ch_r") and d.accepted}
    assert evidence_cfg.corner_end_mm > 0 and len(err[0.0]) == len(err[evidence_cfg.corner_end_mm]) == 2, err
    for name, e in err[evidence_cfg.corner_end_mm].items():
        assert np.linalg.norm(e[:2]) < 0.3, (name, e)  # a pixel (0.25 mm) and the drawing's texel
    for name, e in err[0.0].items():
        assert e[1] > 0.7, (name, e)


def test_outer_eye_corner_at_the_middle_of_a_blunt_end(evidence_cfg):
    """A fissure whose lateral end is a 2 mm tall vertical edge (white against the lids' skin): ex is the
    edge's middle within 0.3 mm on both eyes; the extreme pixel numpy finds first (corner_end_mm = 0)
    is the edge's top, over 0.5 mm high."""
    import cv2

    from facefit.register.evidence import colour_features

    V, F, uv, tex = _plane(draw=False)
    tex = tex.copy()
    px, x0, y1 = 0.2, -60.0, 20.0
    truth = _truth()
    for side, (cx, cy) in EYE.items():
        poly = np.array([[-12, 0], [-4, 4], [4, 4], [12, 1], [12, -1], [4, -4], [-4, -4]], np.float64)
        poly[:, 0] *= np.sign(cx)
        poly += [cx, cy]
        cv2.fillPoly(tex, [np.round(np.c_[(poly[:, 0] - x0) / px, (y1 - poly[:, 1]) / px]).astype(np.int32)], WHITE)
        cv2.ellipse(tex, (int((cx - x0) / px), int((y1 - cy) / px)), (int(3.5 / px), int(3.5 / px)), 0, 0, 360, IRIS, -1)
    err = {}
    for end in (evidence_cfg.corner_end_mm, 0.0):
        dets, _ = colour_features(V, F, uv, tex, truth, dataclasses.replace(evidence_cfg, corner_end_mm=end))
        err[end] = {d.name: d.point - truth[d.name] for d in dets if d.name.startswith("ex") and d.accepted}
    assert len(err[0.0]) == len(err[evidence_cfg.corner_end_mm]) == 2, err
    for name, e in err[evidence_cfg.corner_end_mm].items():
        assert np.linalg.norm(e[:2]) < 0.3, (name, e)  # a pixel (0.25 mm) and the drawing's texel
    for name, e in err[0.0].items():
        assert e[1] > 0.5, (name, e)


# the generic head's mouth corners (the prior's mean shape): 49.8 mm apart, as the drawn lips' 48
MEAN_MOUTH = {"ch_l": np.array([24.9, -45.0, 0.0]), "ch_r": np.array([-24.9, -45.0, 0.0])}


def _mouth_dets(tex, prior, cfg, mean_shape=MEAN_MOUTH) -> dict:
    from facefit.register.evidence import colour_features

    V, F, uv, _ = _plane(draw=False)
    return {d.name: d for d in colour_features(V, F, uv, tex, prior, cfg, mean_shape=mean_shape)[0]}


def _draw(tex, poly_mm, color) -> None:
    """Fill a polygon given in head-frame mm (k, 2) into the plane's texture."""
    import cv2

    px, x0, y1 = 0.2, -60.0, 20.0
    poly = np.asarray(poly_mm, np.float64)
    cv2.fillPoly(tex, [np.round(np.c_[(poly[:, 0] - x0) / px, (y1 - poly[:, 1]) / px]).astype(np.int32)], color)


def test_mouth_much_wider_than_the_prior_is_kept(evidence_cfg):
    """OOD s0004: lips 53 mm wide where the prior fit's mouth is 40 (its corners 6-7 mm medial and 4-5
    forward of them). The prior-relative rule counted that narrowness twice (the width factor, 0.45,
    times the offset's, 0.55) and refused both corners; judged by what the width change leaves, both
    are kept within 1 mm of the drawn corners, at a lower confidence than with the prior on them."""
    _, _, _, tex = _plane()
    truth = _truth()
    prior = dict(truth)
    prior["ch_l"] = truth["ch_l"] + np.array([-6.0, 0.0, 4.5])
    prior["ch_r"] = truth["ch_r"] + np.array([6.0, 0.0, 4.5])
    dets = _mouth_dets(tex, prior, evidence_cfg)
    near = _mouth_dets(tex, truth, evidence_cfg)
    for n in ("ch_l", "ch_r"):
        assert dets[n].accepted, dets[n]
        assert np.linalg.norm(dets[n].point - truth[n]) < 1.0, dets[n]
        assert dets[n].offset_mm > 7.0  # the old rule's offset factor: 1 - 0.5 x 7.4 / 8
        assert evidence_cfg.min_confidence <= dets[n].confidence < near[n].confidence - 0.2, (dets[n], near[n])
    # the same without the mean shape (colour_features' default): the pair's check alone keeps them
    assert all(_mouth_dets(tex, prior, evidence_cfg, None)[n].accepted for n in ("ch_l", "ch_r"))


@pytest.mark.parametrize("extra_mm", [8.0, 9.0, 10.0])
def test_one_mouth_corner_moved_is_refused(evidence_cfg, extra_mm):
    """A wrong detection: lip-coloured shadow running on from the left corner, so that ch_l is found
    8-10 mm lateral of the drawn corner (the prior on the truth). The pair's width change leaves half of
    that on both corners: ch_l, as far from its own prior point, is refused; ch_r, on its prior point,
    is kept; ls and li, found at the middle of the lips' colour (4-5 mm off the midline), are refused
    too (pair_residual_mm as loose as the offset limit, 8 mm, would take the wrong corner)."""
    _, _, _, tex = _plane()
    tex = tex.copy()
    cx, cy = MOUTH
    x = cx + MOUTH_HALF[0]
    _draw(tex, [[x - 3, cy + 1.0], [x + extra_mm, cy + 0.6], [x + extra_mm, cy - 0.6], [x - 3, cy - 1.0]], LIPS)
    truth = _truth()
    cfg = dataclasses.replace(evidence_cfg, mouth_margin_mm=14.0)  # a window that reaches the shadow's end
    dets = _mouth_dets(tex, truth, cfg)
    assert abs(dets["ch_l"].point[0] - (truth["ch_l"][0] + extra_mm)) < 1.0, dets["ch_l"]  # the detector is fooled
    assert not dets["ch_l"].accepted and "symmetric" in dets["ch_l"].why, dets["ch_l"]
    assert dets["ch_r"].accepted and np.linalg.norm(dets["ch_r"].point - truth["ch_r"]) < 1.0, dets["ch_r"]
    for n in ("ls", "li"):  # found at the middle of the lips' colour, half the shadow's length off the midline
        assert not dets[n].accepted and "midline" in dets[n].why, dets[n]
        assert abs(dets[n].point[0] - truth[n][0]) > 3.5, dets[n]
    loose = _mouth_dets(tex, truth, dataclasses.replace(cfg, pair_residual_mm=cfg.max_offset_mm))["ch_l"]
    assert loose.accepted, loose  # the test can fail: a limit as loose as the offset's (8 mm) takes it


def test_mouth_found_on_the_nostrils_is_refused(evidence_cfg):
    """A wrong detection: pale lips, and dark nostrils (two blobs joined by the columella's shadow)
    12 mm above the prior's mouth, found in their place (a search reaching that far): every point is
    refused, the corners for their shift (what no width change explains) and their 26 mm separation."""
    _, _, _, tex = _plane(draw=False)
    tex = tex.copy()
    cx, cy = MOUTH
    ny = cy + 12.0
    import cv2

    px, x0, y1 = 0.2, -60.0, 20.0
    for sx in (-1, 1):
        cv2.ellipse(tex, (int((cx + sx * 8.0 - x0) / px), int((y1 - ny) / px)), (int(5.0 / px), int(2.5 / px)),
                    0, 0, 360, (90, 45, 40), -1)
    _draw(tex, [[cx - 4, ny + 1], [cx + 4, ny + 1], [cx + 4, ny - 1], [cx - 4, ny - 1]], (110, 60, 50))
    cfg = dataclasses.replace(evidence_cfg, seed_mm=14.0)
    dets = _mouth_dets(tex, _truth(), cfg)
    assert dets["ch_l"].point is not None and abs(dets["ch_l"].point[1] - ny) < 2.0, dets["ch_l"]  # fooled
    for n in ("ch_l", "ch_r", "ls", "li"):
        assert not dets[n].accepted, dets[n]
    # the pair's check by itself, without the mean shape's width range
    dets = _mouth_dets(tex, _truth(), cfg, None)
    for n in ("ch_l", "ch_r"):
        assert not dets[n].accepted and "symmetric" in dets[n].why, dets[n]


def test_mouth_corners_far_off_the_mean_shapes_width_are_refused(evidence_cfg):
    """Symmetric corners (no pair residual) 20 % closer together than mouth_width_range allows against the
    mean shape's are refused; the same lips with a mean shape of their own width are kept."""
    _, _, _, tex = _plane()
    truth = _truth()
    narrow = {n: p * [evidence_cfg.mouth_width_range[1] * 1.25, 1.0, 1.0] for n, p in MEAN_MOUTH.items()}
    dets = _mouth_dets(tex, truth, evidence_cfg, narrow)
    for n in ("ch_l", "ch_r"):
        assert not dets[n].accepted and "mean shape" in dets[n].why, dets[n]
    assert all(_mouth_dets(tex, truth, evidence_cfg)[n].accepted for n in ("ch_l", "ch_r"))


def test_eye_corner_on_the_eyebrow_is_refused(evidence_cfg):
    """A wrong detection: the left eye's fissure pale (no sclera in the texture) and a dark brow 3 mm
    above the prior's en-ex line: what the detector finds there is refused, not taken for the eye."""
    _, _, _, tex = _plane(draw=False)
    tex = tex.copy()
    truth = _truth()
    for side, (cx, cy) in EYE.items():
        if side == "r":
            import cv2

            px, x0, y1 = 0.2, -60.0, 20.0
            cv2.ellipse(tex, (int((cx - x0) / px), int((y1 - cy) / px)), (int(EYE_HALF[0] / px), int(EYE_HALF[1] / px)),
                        0, 0, 360, WHITE, -1)
            cv2.ellipse(tex, (int((cx - x0) / px), int((y1 - cy) / px)), (int(3.5 / px), int(3.5 / px)), 0, 0, 360, IRIS, -1)
    cx, cy = EYE["l"]
    _draw(tex, [[cx - 16, cy + 3.0], [cx + 18, cy + 4.5], [cx + 18, cy + 7.5], [cx - 16, cy + 6.0]], (70, 50, 40))
    from facefit.register.evidence import colour_features

    V, F, uv, _ = _plane(draw=False)
    dets = {d.name: d for d in colour_features(V, F, uv, tex, truth, evidence_cfg)[0]}
    for n in ("en_l", "ex_l"):
        assert not dets[n].accepted, dets[n]
    for n in ("en_r", "ex_r"):
        assert dets[n].accepted, dets[n]
