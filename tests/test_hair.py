"""Hair with volume in the simulation (synth/hair.py), hair found from roughness (register/hair.py), and
the scan-noise estimator (register/roughness.py)."""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))  # bench_register, bench_scan_noise


def _synth_cfg(share: float) -> dict:
    from facefit.config import load_config

    cfg = load_config()["synth"]
    return {**cfg, "hair_volume_share": share}


@pytest.fixture(scope="module")
def hair_scan(facefit_home):
    """A scan of subject 0 (seed 5) with hair volume, its params, base vertices and the scan
    of the same subject with a cap instead."""
    from facefit.synth.population import sample_subject, subject_base_vertices
    from facefit.synth.scanner import scan_subject

    p_hair = sample_subject(0, seed=5, cfg=_synth_cfg(1.0))
    p_cap = sample_subject(0, seed=5, cfg=_synth_cfg(0.0))
    base = subject_base_vertices(p_cap)
    # full resolution: roughness at a few mm needs the scanner's own spacing (low: 2.5 mm)
    s_hair, _ = scan_subject(base, p_hair, "full")
    s_cap, _ = scan_subject(base, p_cap, "full")
    return p_hair, p_cap, base, s_hair, s_cap


def test_hair_volume_params_share_and_own_stream(facefit_home):
    from facefit.synth.population import sample_subject

    cfg1, cfg0 = _synth_cfg(1.0), _synth_cfg(0.0)
    for i in range(4):
        a, b = sample_subject(i, seed=3, cfg=cfg1), sample_subject(i, seed=3, cfg=cfg0)
        lo, hi = cfg1["hair_volume_mm"]
        assert lo <= a["hair_volume_mm"] <= hi
        assert "hair_volume_mm" not in b
        # the hair's own stream: every other parameter as without it
        assert {k: v for k, v in a.items() if not k.startswith("hair_volume")} == b
    # a share of one half gives some subjects hair and some not
    half = [("hair_volume_mm" in sample_subject(i, seed=3, cfg=_synth_cfg(0.5))) for i in range(30)]
    assert 5 < sum(half) < 25


def test_hair_shell_thickness(hair_scan):
    from facefit.synth import albedo as alb
    from facefit.synth.hair import hair_volume_vertices, hairline_height
    from facefit.synth.scanner import _scene_topology

    p, _, base, _, _ = hair_scan
    tris, _, part, _ = _scene_topology()
    eyes = alb.eye_centers(base)
    V, t = hair_volume_vertices(base, tris[part == 0], eyes, p, 0.25, 12.0)
    h = hairline_height(base, eyes, p)
    assert t.max() <= p["hair_volume_mm"] * (1 + 1.5 * 0.25) + 1e-9 and t.max() >= 0.8 * p["hair_volume_mm"]
    assert np.all(t[h <= 0] == 0)  # nothing below the hairline: the face is untouched
    np.testing.assert_allclose(np.linalg.norm(V - base, axis=1), t, atol=1e-9)
    # outward: the shell's points are further from the head's centre than the skull's
    crown = t > 5
    c = base[crown].mean(0) - [0, 60, 0]
    assert (np.linalg.norm(V[crown] - c, axis=1) > np.linalg.norm(base[crown] - c, axis=1)).mean() > 0.95


def test_hair_scan_stands_off_the_skull(hair_scan):
    """The scan of the hair-volume subject lies over the truth skull by about the hair's thickness at the
    crown, the cap scan of the same subject on it; the face is the same in both."""
    from bench_register import surface_distance

    from facefit.generic import load_generic_head
    from facefit.mesh import apply_transform

    p, _, base, s_hair, s_cap = hair_scan
    head = load_generic_head()
    hv = head.from_base(base)
    off = {}
    for name, s in (("hair", s_hair), ("cap", s_cap)):
        P = apply_transform(np.linalg.inv(s.scan_from_subject), s.mesh.vertices)
        top = P[:, 1] > hv[:, 1].max() - 15  # the crown
        off[name] = float(np.median(surface_distance(P[top], hv, head.faces)))
    assert off["cap"] < 1.5
    assert off["hair"] > 0.5 * p["hair_volume_mm"]


def test_find_hair_rough_on_hair_not_on_cap(hair_scan):
    """On the truth head as the fit, hair_find marks the scalp under hair with volume as rough, and none of
    the cap scan's scalp (a cap is smooth) nor of the face."""
    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.mesh import apply_transform
    from facefit.register.config import fit_config
    from facefit.register.hair import find_hair
    from facefit.register.local import ScanSurface
    from facefit.synth import albedo as alb
    from facefit.synth.hair import hairline_height

    p, _, base, s_hair, s_cap = hair_scan
    fc = fit_config(load_config())
    head = load_generic_head()
    hv = head.from_base(base)
    under = hairline_height(hv, alb.eye_centers(base), p) > p["hair_volume_ramp_mm"]
    found = {}
    for name, s in (("hair", s_hair), ("cap", s_cap)):
        surface = ScanSurface.build(s.mesh, fc.surface)
        V = apply_transform(s.scan_from_subject, hv)
        found[name] = find_hair(V, head.faces, surface, head, fc.hair, fc.texture)
    hair = found["hair"].rough
    assert hair[under].mean() > 0.4, hair[under].mean()
    assert hair[~under].mean() < 0.1
    assert found["cap"].rough.sum() < 0.05 * under.sum()
    assert found["cap"].colour[under].mean() > 0.3  # the cap's colour is found, it is kept (colour_prior_weight)
    w = found["hair"].weights(0.0, 1.0, 1.01)  # a share no colour reaches: the rough vertices alone
    assert np.all(w[hair] == 0.0) and np.all(w[~hair] == 1.0)
    assert np.all(found["cap"].weights(0.0, 1.0, 0.25) == 1.0)  # the cap kept: nothing of it rough
    w = found["hair"].weights(0.0, 1.0, 0.0)  # hair's colour goes with its roughness
    assert np.all(w[found["hair"].colour | hair] == 0.0)


def test_noise_estimator_on_a_sphere():
    from facefit.register.roughness import estimate_noise

    rng = np.random.default_rng(1)
    th, ph = np.meshgrid(np.linspace(0.3, 1.3, 120), np.linspace(-0.7, 0.7, 120))
    n = np.stack([np.sin(th) * np.sin(ph), np.cos(th), np.sin(th) * np.cos(ph)], -1).reshape(-1, 3)
    P = 90.0 * n
    assert estimate_noise(P, P, 24, 0.8, 2000).sigma_mm < 0.01
    for sigma in (0.1, 0.25):
        e = estimate_noise(P + sigma * rng.standard_normal((len(P), 1)) * n, P, 24, 0.8, 2000)
        assert abs(e.sigma_mm - sigma) < 0.1 * sigma, (sigma, e.sigma_mm)


@pytest.mark.parametrize("kind", ["cylindrical", "structured-light"])
def test_noise_estimator_on_simulated_scans(facefit_home, kind):
    """A scan with known range noise against the same scan without: the estimate within 20 % of the true
    noise along the normal (the noisy points' RMS distance to the clean scan's surface) over the face."""
    from bench_scan_noise import face_points, true_normal_noise

    from facefit.config import load_config, section
    from facefit.generic import load_generic_head
    from facefit.mesh import apply_transform, sampled_median_edge
    from facefit.register.roughness import estimate_noise
    from facefit.synth.config import ScannerConfig, StructuredLightConfig
    from facefit.synth.population import sample_subject, subject_base_vertices
    from facefit.synth.scanner import scan_subject

    cfg = load_config()
    sc = section(cfg, "scanner", ScannerConfig)
    sl = section(cfg, "scanner.structured_light", StructuredLightConfig)
    p = sample_subject(1, seed=2)
    base = subject_base_vertices(p)
    scans = {}
    for s in (0.0, 0.3):
        scans[s], _ = scan_subject(base, p, "full", dataclasses.replace(sc, depth_noise_mm=(s, s)), kind=kind,
                                   structured_light=dataclasses.replace(sl, depth_noise_mm=(s, s)))
    head = load_generic_head()
    prn = apply_transform(scans[0.3].scan_from_subject, head.from_base(base)[[head.points("landmarks")["prn"]]])[0]
    noisy, clean = scans[0.3].mesh, scans[0.0].mesh
    on = face_points(noisy.vertices, prn)
    truth = true_normal_noise(noisy.vertices[on], clean.vertices, clean.faces)
    est = estimate_noise(noisy.vertices, noisy.vertices[on], 24, sampled_median_edge(noisy.vertices, noisy.faces), 2000)
    assert 0.15 < truth < 0.3
    assert abs(est.sigma_mm - truth) < 0.2 * truth, (truth, est.sigma_mm)


def test_noise_estimate_says_when_it_is_only_an_upper_bound():
    """A faceted surface (a sphere of 5 mm flat triangles, re-sampled at 1 mm, no noise) gives a residual
    that grows with the neighbourhood: reported as an upper bound, with no sigma_mm; the same surface with
    0.2 mm of noise along its normals is a measurement within 15 %."""
    import open3d as o3d

    from facefit.mesh import vertex_normals
    from facefit.register.decimate import subdivide_midpoint
    from facefit.register.roughness import estimate_noise

    s = o3d.geometry.TriangleMesh.create_sphere(radius=90.0, resolution=70)
    V, F = np.asarray(s.vertices), np.asarray(s.triangles)
    V, F, _ = subdivide_midpoint(V, F, None, 2)  # the same flat facets, 4x finer sampling
    face = V[:, 2] > 40.0
    e = estimate_noise(V, V[face], 24, 1.0, 2000, check_k=12, bound_ratio=1.15)
    assert e.upper_bound and e.scale_ratio > 1.3
    rep = e.report()
    assert rep["upper_bound"] and "sigma_mm" not in rep and rep["sigma_at_most_mm"] >= 0.0 and "note" in rep
    Vn = V + 0.2 * np.random.default_rng(0).standard_normal((len(V), 1)) * vertex_normals(V, F)
    e = estimate_noise(Vn, Vn[face], 24, 1.0, 2000, check_k=12, bound_ratio=1.15)
    assert not e.upper_bound and abs(e.sigma_mm - 0.2) < 0.03, e
    assert e.report()["sigma_mm"] == round(e.sigma_mm, 4)
