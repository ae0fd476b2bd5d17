"""The simulated lips' colour border agrees with the annotated ls, li, ch (synth/vermilion.py).

A colour detector of the vermilion border (register/evidence.py) must find, on a simulated scan,
the point the simulated truth calls ls / li / ch: the albedo's lip border has to pass through the
annotated vertices on every generated subject, not only on the base head.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

# the border (lip_weight = 0.5) within this of the annotated vertex, and ch at the lip colour's lateral end
TOLERANCE_MM = 0.3


@pytest.fixture(scope="module")
def synth_cfg(facefit_home):
    from facefit.config import load_config, section
    from facefit.synth.config import SynthConfig

    return section(load_config(), "synth", SynthConfig)


@pytest.fixture(scope="module")
def subjects(facefit_home):
    """The base head and three generated subjects: two of the default population, one of the
    out-of-distribution benchmark's (half b of the targets, free-form bumps of 3-8 mm)."""
    from facefit import makehuman as mh
    from facefit.config import load_config
    from facefit.synth.population import sample_subject, subject_base_vertices

    sc = load_config()["synth"]
    ood = dict(sc, targets_half="b", free_form_amplitude_mm=[3.0, 8.0])
    out = [("base head", mh.load_base_mesh()["vertices"])]
    out += [(f"s{i}", subject_base_vertices(sample_subject(i, 31, sc), sc)) for i in (0, 1)]
    out += [("ood s2", subject_base_vertices(sample_subject(2, 31, ood), ood))]
    return out


def test_lip_border_passes_through_annotated_points(synth_cfg, subjects):
    from facefit.synth.vermilion import lip_border_offsets

    assert synth_cfg.lip_region == "vermilion"
    for name, V in subjects:
        off = lip_border_offsets(V, synth_cfg)
        for k in ("ls", "li", "ch_l", "ch_r"):
            assert off[k] <= TOLERANCE_MM, (name, k, off)
        for k in ("ch_l_lateral", "ch_r_lateral"):
            assert abs(off[k]) <= TOLERANCE_MM, (name, k, off)


def test_makehuman_mask_border_misses_ls(synth_cfg, subjects):
    """The former simulation (MakeHuman's painted lips mask) fails the same check: its upper border
    lies 1.4 mm (base head) to 2 mm (subjects) above the annotated ls."""
    from facefit.synth.vermilion import lip_border_offsets

    old = dataclasses.replace(synth_cfg, lip_region="makehuman_mask")
    for name, V in subjects[:2]:
        assert lip_border_offsets(V, old)["ls"] > 1.0, name


def test_scan_colour_is_lip_below_ls_and_skin_above(synth_cfg, subjects):
    """albedo_at (what the scanner paints) turns from skin to lip across ls along the midline."""
    from facefit.generic import load_generic_head
    from facefit.synth import albedo as alb

    head = load_generic_head()
    ls = int(head.base_index[head.points("landmarks")["ls"]])
    tris, tri_uv = alb.body_triangles()
    _, V = subjects[1]
    # the midline triangles at ls: sample their uv 1 mm above and below ls along the surface
    near = np.flatnonzero((tris == ls).any(1))
    from facefit.synth.vermilion import surface_samples

    pts, uv = surface_samples(V, tris[near], tri_uv[near], 30)
    params = {"albedo_seed": 0, "skin_tone": 0.2, "brow_darkness": 0.0, "hair_color": [0.1, 0.1, 0.1]}
    col = alb.albedo_at(pts, uv, alb.eye_centers(V), params, synth_cfg)
    mid = np.abs(pts[:, 0] - V[ls, 0]) < 0.3
    above = mid & (pts[:, 1] > V[ls, 1] + 0.8)
    below = mid & (pts[:, 1] < V[ls, 1] - 0.8)
    assert above.sum() > 5 and below.sum() > 5
    # lip_tint lowers green most: the lip side is redder than the skin side
    red = col[:, 0] / np.maximum(col[:, 1], 1e-6)
    assert red[below].min() > red[above].max()


def _mouth_plane(slit_half_mm: float, lips_half_mm: float):
    """A flat textured grid (1 mm cells, z = 0, x -40..40, y -20..20) with lips drawn as an ellipse of
    half-width lips_half_mm and, along y = 0, a slit 1 mm tall and slit_half_mm long cut out of the
    mesh (a scanner's unreached mouth corners). Returns (vertices, faces, uv, texture)."""
    import cv2

    x0, x1, y0, y1, px = -40.0, 40.0, -20.0, 20.0, 0.1
    tex = np.zeros((int((y1 - y0) / px), int((x1 - x0) / px), 3), np.uint8)
    tex[:] = (200, 150, 120)
    cv2.ellipse(tex, (int(-x0 / px), int(y1 / px)), (int(lips_half_mm / px), int(7.0 / px)), 0, 0, 360,
                (150, 70, 70), -1)
    gx, gy = np.meshgrid(np.linspace(x0, x1, 81), np.linspace(y0, y1, 41))
    V = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    uv = np.stack([(V[:, 0] - x0) / (x1 - x0), (V[:, 1] - y0) / (y1 - y0)], 1)
    i = (np.arange(80)[None, :] + 81 * np.arange(40)[:, None]).ravel()
    F = np.concatenate([np.stack([i, i + 1, i + 82], 1), np.stack([i, i + 82, i + 81], 1)])
    c = V[F].mean(1)
    slit = (np.abs(c[:, 1]) < 0.5) & (np.abs(c[:, 0]) < slit_half_mm)
    return V, F[~slit], uv, tex


def test_mouth_corners_at_the_slit_ends_beyond_the_lip_colour():
    """ch is the slit's lateral end (a hole of the scan), 3 mm beyond the lip colour's tips; without
    joining the holes the detector stops at the colour's tip (the simulated scans' 1.8 mm ch error)."""
    from facefit.config import load_config, section
    from facefit.register.config import EvidenceConfig
    from facefit.register.evidence import colour_features

    cfg = section(load_config(), "register.evidence", EvidenceConfig)
    assert cfg.mouth_holes_join
    V, F, uv, tex = _mouth_plane(slit_half_mm=24.0, lips_half_mm=21.0)
    truth = {"ch_l": np.array([24.0, 0.0, 0.0]), "ch_r": np.array([-24.0, 0.0, 0.0]),
             "ls": np.array([0.0, 7.0, 0.0]), "li": np.array([0.0, -7.0, 0.0])}
    eyes = {"en_l": [30.0, 30.0, 0.0], "ex_l": [40.0, 30.0, 0.0], "en_r": [-30.0, 30.0, 0.0], "ex_r": [-40.0, 30.0, 0.0]}
    prior = {n: p + np.array([1.0, 1.0, 0.0]) for n, p in truth.items()} | {n: np.array(p) for n, p in eyes.items()}
    for join, within in ((True, 0.8), (False, None)):
        dets, _ = colour_features(V, F, uv, tex, prior, dataclasses.replace(cfg, mouth_holes_join=join))
        got = {d.name: d for d in dets if d.name in truth}
        for n in ("ls", "li"):
            assert got[n].accepted and np.linalg.norm(got[n].point - truth[n]) < 0.8, (join, n, got[n])
        for n in ("ch_l", "ch_r"):
            err = np.linalg.norm(got[n].point - truth[n])
            assert (err < within) if join else (err > 2.0), (join, n, err)


def test_caruncle_colour_ends_at_the_annotated_eye_corners(synth_cfg, subjects):
    """The fissure's pink (the caruncle, the lids' rims: synth/fissure.py) ends at the annotated en and
    ex: its border within TOLERANCE_MM of them and its reach along x ending there, on every subject."""
    from facefit.generic import load_generic_head
    from facefit.synth.albedo import lash_root
    from facefit.synth.fissure import caruncle_weight
    from facefit.synth.vermilion import colour_border_offsets

    head = load_generic_head()
    lm = head.points("landmarks")
    corners = {k: int(head.base_index[lm[k]]) for k in ("en_l", "en_r", "ex_l", "ex_r")}
    for name, V in subjects:
        off = colour_border_offsets(V, lambda uv: caruncle_weight(uv, synth_cfg, lash_root()), corners)
        for k in corners:
            assert off[k] <= TOLERANCE_MM, (name, k, off)
        # ex: the pink's lateral end (en is its medial end, checked by the border distance above)
        for k in ("ex_l", "ex_r"):
            assert abs(off[k + "_lateral"]) <= TOLERANCE_MM, (name, k, off)


def test_cached_line_equals_a_fresh_search(synth_cfg):
    from facefit import makehuman as mh
    from facefit.synth import vermilion

    vermilion._base_head_line.cache_clear()
    cached = vermilion.base_head_vermilion_line(synth_cfg)  # from FACEFIT_HOME/cache after the first build
    fresh = vermilion.find_vermilion_line(mh.load_base_mesh()["vertices"], synth_cfg)
    np.testing.assert_array_equal(cached.uv, fresh.uv)
    np.testing.assert_array_equal(cached.points, fresh.points)
    assert cached.mm_per_uv == fresh.mm_per_uv
    assert vermilion._line_cache_path(mh.load_base_mesh()["vertices"], synth_cfg).is_dir()


def test_cached_fissure_equals_a_fresh_search_and_a_changed_key_recomputes(monkeypatch):
    """The caruncle outline (fissure_polygons) is read from FACEFIT_HOME/cache/fissure_<key> bit for bit
    as find_fissure_polygons computes it; another lash_root_mm or facefit version is another key, which
    computes (and stores) the outline anew."""
    import shutil

    import facefit
    from facefit import makehuman as mh
    from facefit.config import load_config, section
    from facefit.head_config import AnnotationConfig
    from facefit.synth import fissure

    base = mh.load_base_mesh()["vertices"]
    lash = float(section(load_config(), "annotation", AnnotationConfig).lash_root_mm)
    fissure.fissure_polygons.cache_clear()
    fissure.fissure_polygons(lash)  # computed or read, the file is there afterwards
    path = fissure._polygons_cache_path(base, lash)
    assert path.is_dir()
    calls = []
    find = fissure.find_fissure_polygons
    monkeypatch.setattr(fissure, "find_fissure_polygons", lambda *a: calls.append(a) or find(*a))
    fissure.fissure_polygons.cache_clear()
    cached = fissure.fissure_polygons(lash)
    assert calls == []  # read from the cache
    for (uv, k), (uv0, k0) in zip(cached, find(base, lash)):
        np.testing.assert_array_equal(uv, uv0)
        assert k == k0
    other = lash + 0.5
    monkeypatch.setattr(facefit, "__version__", facefit.__version__ + "+test")  # a key no run has made
    new_path = fissure._polygons_cache_path(base, other)
    assert new_path != path and new_path != fissure._polygons_cache_path(base, lash) and not new_path.exists()
    try:
        fissure.fissure_polygons.cache_clear()
        recomputed = fissure.fissure_polygons(other)
        assert len(calls) == 1 and calls[0][1] == other and new_path.is_dir()
        for (uv, k), (uv0, k0) in zip(recomputed, find(base, other)):
            np.testing.assert_array_equal(uv, uv0)
            assert k == k0
    finally:
        shutil.rmtree(new_path, ignore_errors=True)
        fissure.fissure_polygons.cache_clear()
