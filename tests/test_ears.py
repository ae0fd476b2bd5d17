"""Ear textures (paper section 6.3): Eq. 16-19, the ear-points file, ear_textures on a simulated scan."""
from __future__ import annotations

import json

import numpy as np
import pytest

from facefit.errors import FacefitError


@pytest.fixture(scope="session")
def ear_cfg():
    from facefit.config import load_config, section

    return section(load_config(), "texture.ears")


@pytest.fixture(scope="session")
def fitted_scan(small_db, tmp_path_factory):
    """(fit, scan) of the small database's first scan."""
    from facefit.config import load_config
    from facefit.io import read_scan
    from facefit.register.fit import fit_scan

    scan_dir = sorted((small_db / "scans").iterdir())[0]
    scan, _ = read_scan(scan_dir / "scan.obj")
    return fit_scan(scan, None, load_config()), scan, scan_dir.name


def _points(P):
    names = ("sa", "sba", "pa", "obs", "obi", "concha")
    return {n: P[i] for i, n in enumerate(names)}


def test_global_alignment_recovers_a_similarity(ear_cfg):
    from facefit.texture.ears import global_alignment

    rng = np.random.default_rng(1)
    P = rng.uniform(0, 50, (6, 2))
    a = np.radians(23.0)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    Q = 1.7 * P @ R.T + [12.0, -5.0]
    A = global_alignment(_points(P), _points(Q), ear_cfg)
    np.testing.assert_allclose(P @ A[:, :2].T + A[:, 2], Q, atol=1e-9)


def test_global_alignment_scales_width_and_height_apart(ear_cfg):
    from facefit.texture.ears import global_alignment

    P = np.array([[0.0, 0], [0, 60], [30, 30], [-5, 5], [-5, 55], [10, 30]])  # sa, sba, pa, obs, obi
    Q = P * [2.0, 1.0]  # twice as wide, as tall
    A = global_alignment(_points(P), _points(Q), ear_cfg)
    # s_v from P2P7 (1), s_u from P5 - P^m (2): the five global points land on their targets
    np.testing.assert_allclose((P @ A[:, :2].T + A[:, 2])[:5], Q[:5], atol=1e-9)


def test_local_adaptation_modes():
    from facefit.texture.ears import local_adaptation

    rng = np.random.default_rng(2)
    p = rng.uniform(0, 100, (14, 2))
    target = p + rng.normal(0, 3, p.shape)
    x = np.concatenate([p, rng.uniform(0, 100, (50, 2))])
    mu = 0.05 * np.linalg.norm(np.ptp(p, 0))
    inter = local_adaptation(x, p, target, mu, "interpolate")
    np.testing.assert_allclose(p + inter[:14], target, atol=1e-8)  # every feature point meets its target
    paper = local_adaptation(x, p, target, mu, "paper")
    # Eq. 18 as printed: a point far from the others moves 1/(N-1) of its displacement
    ratio = np.linalg.norm(paper[:14], axis=1) / np.linalg.norm(target - p, axis=1)
    assert np.median(ratio) == pytest.approx(1 / 13, rel=0.25)
    assert np.abs(local_adaptation(x, p, target, mu, "none")).max() == 0.0


def test_ear_points_file(tmp_path):
    from facefit.texture.ears import read_ear_points, write_ear_points

    pts = {"ear_l_sa": np.array([10.5, 20.0]), "ear_r_pa": np.array([300.0, 40.25])}
    path = write_ear_points(tmp_path / "ears.json", pts, (524, 360, 3))
    back = read_ear_points(path, (524, 360, 3))
    assert set(back) == set(pts) and np.allclose(back["ear_r_pa"], [300.0, 40.25])
    with pytest.raises(FacefitError, match="image"):
        read_ear_points(path, (100, 100, 3))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"points": {"ear_l_sx": [1, 2]}}))
    with pytest.raises(FacefitError, match="did you mean ear_l_s"):
        read_ear_points(bad)
    bad.write_text(json.dumps({"points": {"ear_l_sa": [1]}}))
    with pytest.raises(FacefitError, match="x, y"):
        read_ear_points(bad)
    with pytest.raises(FacefitError, match="not found"):
        read_ear_points(tmp_path / "none.json")
    # per side, and in uv (v up) with the image size
    nested = tmp_path / "nested.json"
    nested.write_text(json.dumps({"image_size": [360, 524], "units": "uv", "l": {"sa": [0.5, 1.0 - 0.5 / 524]}}))
    np.testing.assert_allclose(read_ear_points(nested)["ear_l_sa"], [179.5, 0.0], atol=1e-9)


def test_ear_textures_on_a_simulated_scan(fitted_scan, ear_cfg, small_db):
    from facefit.generic import load_generic_head
    from facefit.io.images import read_image_rgb
    from facefit.texture.binding import sample_image
    from facefit.texture.ears import ear_textures, ear_topology

    fit, scan, sid = fitted_scan
    ears = ear_textures(fit, scan, scan.texture, ear_cfg)
    assert [e.side for e in ears] == ["l", "r"]
    head = load_generic_head()
    albedo = read_image_rgb(small_db / "truth" / sid / "albedo.png")
    for e in ears:
        assert np.array_equal(e.faces, ear_topology(e.side).faces) and len(e.faces) > 500
        assert e.face_uv.shape == (len(e.faces), 3, 2) and (e.face_uv >= 0).all() and (e.face_uv <= 1).all()
        assert e.image.dtype == np.uint8 and e.image.ndim == 3 and e.report["mode"] in ("scan", "mirror", "skin")
        # the ear's colour against the true albedo (one gain: the scan image is lit)
        ours = 255 * sample_image(e.image, e.face_uv.mean(1))
        truth = 255 * sample_image(albedo, head.face_uv[e.faces].mean(1))
        gain = (ours * truth).sum() / (ours * ours).sum()
        assert np.abs(gain * ours - truth).mean() < 25.0, e.report


def test_given_points_are_met(fitted_scan, ear_cfg):
    import dataclasses

    from facefit.texture.ears import ear_textures, ear_topology

    fit, scan, _ = fitted_scan
    cfg = dataclasses.replace(ear_cfg, min_seen_fraction=0.0, min_view_cos=0.0, fallback="skin")
    auto = ear_textures(fit, scan, scan.texture, cfg)[0]
    assert auto.report["mode"] == "scan"
    given = {f"ear_l_{n}": np.asarray(p) + [1.5, -1.0] for n, p in auto.report["points_px"].items()}
    ear = ear_textures(fit, scan, scan.texture, cfg, points=given)[0]
    x0, y0, w, h = ear.report["crop_px"]
    top = ear_topology("l")
    uv = np.zeros((len(top.vertices), 2))
    uv[top.local_faces.ravel()] = ear.face_uv.reshape(-1, 2)
    for n, p in given.items():
        u, v = uv[top.points[n[len("ear_l_"):]]]
        px = np.array([x0 + u * w - 0.5, y0 + (1 - v) * h - 0.5])
        assert np.linalg.norm(px - p) < 0.05, n  # the local adaptation meets the given points (interpolate)
    assert ear.report["points_given"] and ear.report["point_error_px"]["local"] < 1e-6


def test_default_config_and_nested_points(fitted_scan, ear_cfg):
    from facefit.texture.ears import ear_textures

    fit, scan, _ = fitted_scan
    a = ear_textures(fit, scan, scan.texture, ear_cfg)
    b = ear_textures(fit, scan, scan.texture, None)  # the loaded configuration's [texture.ears]
    assert [e.report["mode"] for e in a] == [e.report["mode"] for e in b]
    np.testing.assert_allclose(a[0].face_uv, b[0].face_uv)
    if "points_px" in a[0].report:
        p = {n: np.asarray(v) + 1.0 for n, v in a[0].report["points_px"].items()}
        flat = ear_textures(fit, scan, scan.texture, ear_cfg, {f"ear_l_{n}": v for n, v in p.items()})
        nested = ear_textures(fit, scan, scan.texture, ear_cfg, {"l": p})
        np.testing.assert_allclose(flat[0].face_uv, nested[0].face_uv)
        # the file's JSON as it is (the texture command may pass it unparsed): the same fit
        as_file = ear_textures(fit, scan, scan.texture, ear_cfg,
                               {"image_size": [scan.texture.shape[1], scan.texture.shape[0]],
                                "points": {f"ear_l_{n}": v.tolist() for n, v in p.items()}})
        np.testing.assert_allclose(flat[0].face_uv, as_file[0].face_uv)
    with pytest.raises(FacefitError, match="did you mean"):
        ear_textures(fit, scan, scan.texture, ear_cfg, {"l": {"sax": (1.0, 2.0)}})


def test_automatic_points_round_trip(fitted_scan, ear_cfg, tmp_path):
    """The automatic points written to a file and given back change nothing."""
    from facefit.texture.ears import automatic_ear_points, ear_textures, read_ear_points, write_ear_points

    fit, scan, _ = fitted_scan
    pts = automatic_ear_points(fit, scan, scan.texture.shape, ear_cfg)
    assert len(pts) in (14, 28) and all(k.startswith("ear_") for k in pts)
    path = write_ear_points(tmp_path / "ears.json", pts, scan.texture.shape)
    given = read_ear_points(path, scan.texture.shape)
    a = ear_textures(fit, scan, scan.texture, ear_cfg)
    b = ear_textures(fit, scan, scan.texture, ear_cfg, given)
    for ea, eb in zip(a, b):
        assert ea.report["mode"] == eb.report["mode"]
        np.testing.assert_allclose(ea.face_uv, eb.face_uv, atol=2e-3)  # 3 decimals of a pixel in the file


def test_bad_inputs(fitted_scan, ear_cfg):
    from facefit.texture.ears import ear_textures

    fit, scan, _ = fitted_scan
    with pytest.raises(FacefitError, match="uint8"):
        ear_textures(fit, scan, scan.texture.astype(np.float32), ear_cfg)


def _real_scan_dir():
    """The real scan james (shared/real-scans/james beside the checkout, or $FACEFIT_REAL_SCANS), or None."""
    import os
    from pathlib import Path

    here = Path(__file__).resolve().parents[1]
    for base in filter(None, [os.environ.get("FACEFIT_REAL_SCANS"), here.parent / "shared" / "real-scans",
                              here.parent.parent / "shared" / "real-scans", Path("/work/shared/real-scans")]):
        d = Path(base) / "james"
        if (d / "james.obj").is_file() and (d / "james.jpg").is_file():
            return d
    return None


@pytest.mark.skipif(_real_scan_dir() is None, reason="the real scan (shared/real-scans/james) is not here")
def test_real_scan_ears(ear_cfg):
    """James (two 3/4 camera views, hair over the upper ears): the right ear is seen well enough for its
    own pixels, the left too obliquely: it takes the right ear's texture mirrored."""
    from facefit.config import load_config
    from facefit.io import read_scan
    from facefit.register.fit import fit_scan
    from facefit.texture.ears import ear_textures

    scan, _ = read_scan(_real_scan_dir() / "james.obj")
    fit = fit_scan(scan, None, load_config())
    left, right = ear_textures(fit, scan, scan.texture, ear_cfg)
    assert right.report["mode"] == "scan" and left.report["mode"] in ("scan", "mirror"), (left.report, right.report)
    assert right.report["seen_fraction"] > 0.5
    # skin, not hair or the dark background: the ear's median colour is light and warm
    med = np.median(right.image.reshape(-1, 3).astype(float), 0)
    assert med.mean() > 70 and med[0] > med[2], med


@pytest.fixture(scope="session")
def structured_light_fit(facefit_home, tmp_path_factory):
    """(fit, scan) of one low-resolution frontal structured-light scan (ears barely seen)."""
    from facefit.cli import main
    from facefit.config import load_config
    from facefit.io import read_scan
    from facefit.register.fit import fit_scan

    db = tmp_path_factory.mktemp("sl_db") / "db"
    assert main(["make-db", "--out", str(db), "--n", "1", "--resolution", "low", "--workers", "1",
                 "--scanner", "structured-light", "--seed", "3"]) == 0
    scan_dir = sorted((db / "scans").iterdir())[0]
    scan, _ = read_scan(scan_dir / "scan.obj")
    return fit_scan(scan, None, load_config()), scan


def test_structured_light_ears_fall_back_to_skin(structured_light_fit, ear_cfg):
    """A frontal camera sees the ears edge-on: no ear takes the image's pixels; the skin-tone ears are
    the subject's skin colour (read on the cheek or the ear's seen pixels), not the default."""
    from facefit.texture.ears import ear_textures

    fit, scan = structured_light_fit
    ears = ear_textures(fit, scan, scan.texture, ear_cfg)
    for e in ears:
        assert e.report["mode"] == "skin", e.report
        assert e.report["view_cos"] < ear_cfg.min_view_cos
        assert e.report["skin_samples"] > 0 and e.report["skin_rgb"] != list(map(float, ear_cfg.default_skin))
        assert e.face_uv.shape == (len(e.faces), 3, 2) and (e.face_uv >= 0).all() and (e.face_uv <= 1).all()
