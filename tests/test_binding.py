"""Binding of the fit to the scan: the fold repair's patch, excluded (hair) vertices, the visible face
and the hair and clothing test on a simulated scan with a cap."""
from __future__ import annotations

import numpy as np
import pytest


def test_fold_repair_leaves_a_fold_it_cannot_undo_to_the_unfolding(flat_grid):
    """A fold held by a fixed vertex (a given point pushed across its neighbours): no harmonic fill can
    undo it, so the repair must not grow its patch over the mesh (it re-filled 1123 vertices of a
    fit's mouth and chin); a fold of free vertices is still repaired."""
    from facefit.mesh import face_normals
    from facefit.register.local import repair_foldovers

    ref, F = flat_grid()
    centre = 7 * 15 + 7
    V = ref.copy()
    V[centre, :2] += (2.6, 0.0)  # over its right neighbours: its triangles flip
    assert ((face_normals(V, F) * face_normals(ref, F)).sum(1) < 0).any()
    fixed = np.array([centre])
    out, touched = repair_foldovers(V, ref, F, rings=2, passes=8, fixed=fixed)
    assert touched.sum() <= 25, touched.sum()  # not the whole 225-vertex grid
    assert np.array_equal(out[centre], V[centre])
    # the same fold with the vertex free: the repair undoes it
    out, touched = repair_foldovers(V, ref, F, rings=2, passes=8)
    assert not ((face_normals(out, F) * face_normals(ref, F)).sum(1) < 0).any()
    assert touched[centre]


UNFOLD = dict(area_fraction=0.1, max_passes=300, step_edges=0.25, reach_edges=2.0)


def test_fold_repair_holds_a_pinned_vertex_beside_a_fold(flat_grid):
    """A pinned feature point (raised 1 mm, as the warp put it on its detection) two vertices from a fold
    of free vertices: the repair's re-fill took it back to the surrounding displacement (OOD s0002's
    pinned ch moved 0.5-0.8 mm so, s0015's en_r 5.8 mm); held, it stays exactly on its point and the fold is undone
    around it. A pinned vertex that is itself the fold (pushed across its neighbours) is released."""
    from facefit.mesh import face_normals
    from facefit.register.local import repair_and_unfold, repair_foldovers

    ref, F = flat_grid()
    centre, pin = 7 * 15 + 7, 7 * 15 + 9
    V = ref.copy()
    V[centre, :2] += (2.6, 0.0)
    V[pin, 2] += 1.0
    free, touched = repair_foldovers(V, ref, F, rings=2, passes=8)
    assert touched[pin] and np.linalg.norm(free[pin] - V[pin]) > 0.5  # the old repair moved it
    r = repair_and_unfold(V, ref, ref, F, 2, 8, UNFOLD, 0.25, held={pin: V[pin].copy()})
    assert np.array_equal(r.vertices[pin], V[pin])
    assert not len(r.released) and not r.touched[pin]
    assert not ((face_normals(r.vertices, F) * face_normals(ref, F)).sum(1) < 0).any()
    # holding the folded vertex itself cannot undo its fold: it is released and re-filled
    r = repair_and_unfold(V, ref, ref, F, 2, 8, UNFOLD, 0.25, held={centre: V[centre].copy()})
    assert r.released.tolist() == [centre]
    assert not ((face_normals(r.vertices, F) * face_normals(ref, F)).sum(1) < 0).any()


def test_folding_pins_are_those_near_the_extra_patch(facefit_home):
    """folding_pins: of the pinned points only those within the rings of the patch the repair re-filled
    with the pins (and not without), or whose holding folded, are unpinned; the rule before dropped all."""
    from facefit.generic import load_generic_head
    from facefit.register.features import model_points
    from facefit.register.fit import folding_pins

    head = load_generic_head()
    pts = model_points(head)
    used = {n: head.vertices[pts[n]] for n in ("en_l", "en_r", "ch_l", "ch_r", "li", "prn")}
    extra = np.zeros(head.n_vertices, bool)
    extra[pts["li"]] = True  # a patch at the lower lip
    out = folding_pins(used, extra, [pts["en_r"]], head, rings=2)
    assert set(out) == {"li", "en_r"}
    assert "left a fold" in out["en_r"] and "rings" in out["li"]


def test_excluded_vertices_stay_unbound_and_follow_their_neighbours(flat_grid):
    """local_deform's exclude (hair, clothing): those vertices never bind, and take the harmonic fill of
    the bound displacements (here a uniform 2 mm shift onto the scan plane), not the scan point below."""
    from facefit.config import load_config, section
    from facefit.mesh import Mesh
    from facefit.register.config import LocalConfig
    from facefit.register.local import ScanSurface, local_deform

    scan_v, scan_f = flat_grid(31, 1.0)
    scan_v[:, :2] -= 8.0
    surface = ScanSurface.build(Mesh(scan_v, scan_f))
    fit_v, fit_f = flat_grid(15, 1.0)
    fit_v[:, 2] = 2.0  # 2 mm above the scan plane
    fit_v[7 * 15 + 7, 2] = 4.0  # a bump the scan does not have
    exclude = np.zeros(len(fit_v), bool)
    exclude[7 * 15 + 7] = True
    cfg = section(load_config(), "register.local", LocalConfig)
    out = local_deform(fit_v, fit_f, surface, cfg, 60.0, exclude=exclude)
    assert not out["bound"][exclude].any()
    assert out["bound"][~exclude].mean() > 0.9
    assert np.allclose(out["vertices"][~exclude & out["bound"], 2], 0.0, atol=1e-5)
    # the excluded bump moved down with its neighbours (by 2 mm), it did not snap onto the plane
    assert out["vertices"][7 * 15 + 7, 2] == pytest.approx(2.0, abs=0.05)


@pytest.fixture(scope="module")
def capped_fits(small_db):
    """A small_db scan (a bathing cap, hair below it) fitted automatically with the hair test on and off."""
    from facefit.config import load_config
    from facefit.io import read_scan
    from facefit.register.fit import fit_scan

    scan, _ = read_scan(sorted((small_db / "scans").iterdir())[0] / "scan.obj", units="mm")
    cfg = load_config()
    cfg["register"]["local"]["hair_from_colour"] = True
    on = fit_scan(scan, cfg=cfg)
    cfg["register"]["local"]["hair_from_colour"] = False
    off = fit_scan(scan, cfg=cfg)
    return scan, on, off


def test_cap_and_hair_unbind_but_the_face_stays(capped_fits):
    """The hair test unbinds the cap and hair over the scalp (the [texture] section's colour test), never
    the inner face (brows, stubble, lips are skin the scan saw); the visible face is in the report and
    is the larger share (the eyeballs' backs and the mouth's inside are not in it)."""
    from facefit.generic import load_generic_head
    from facefit.register.rigid import inner_face_vertices

    _, on, off = capped_fits
    head = load_generic_head()
    inner = inner_face_vertices(head)
    hair = off.bound & ~on.bound
    assert on.report["hair_unbound"]["unbound"] > 50
    assert hair.sum() > 50
    assert hair[inner].mean() < 0.02, hair[inner].sum()
    for r in (on, off):
        vis = r.report["visible_face_bound_fraction"]
        assert r.report["face_bound_fraction"] < vis <= 1.0
        assert 0 < r.report["visible_face_vertices"] < inner.sum()
    assert "hair_unbound" not in off.report


def test_bench_reads_the_reports_visible_face(capped_fits):
    """tools/bench_ood.py's visible-face figure is the report's (one definition)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import bench_ood

    _, on, _ = capped_fits
    assert bench_ood.visible_face_bound(on) == (on.report["visible_face_bound_fraction"], on.report["visible_face_vertices"])
