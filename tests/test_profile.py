"""The midline profile check of automatic fits (facefit.register.profile and fit._feature_refit):
the plane cut, the nose tip and lips' line found on a profile, and a prior fit that slid down the face
pulled back by the re-fit."""
from __future__ import annotations

import numpy as np
import pytest

from facefit.mesh import apply_transform, procrustes


@pytest.fixture(scope="module")
def rc():
    from facefit.config import load_config, section

    return section(load_config(), "register.profile")


def test_plane_section_lies_on_the_plane_and_the_sphere():
    import open3d as o3d

    from facefit.register.profile import plane_section

    s = o3d.geometry.TriangleMesh.create_sphere(radius=50.0, resolution=40)
    P = plane_section(np.asarray(s.vertices), np.asarray(s.triangles), np.array([1.0, 0.0, 0.0]), 10.0)
    assert len(P) > 50
    assert np.allclose(P[:, 0], 10.0)
    r = np.linalg.norm(P, axis=1)
    assert r.max() <= 50.0 + 1e-9 and r.min() > 49.0  # chords of the tessellated sphere
    # the circle all round: points on every side of its centre
    ang = np.arctan2(P[:, 2], P[:, 1])
    assert np.ptp(ang) > 1.9 * np.pi


def synthetic_profile(crease: bool = True, bin_mm: float = 0.5):
    """y from +60 to -70 mm (top to bottom) and a face-like depth z(y): brow, a nose tip at y = 0, an
    unseen stretch under the nose, upper and lower lips with (or without) a 1.5 mm V crease at
    y = -24 between them, the broad chin-lip hollow at -38 and the chin at -48."""
    y = 60.0 - (np.arange(int(130 / bin_mm)) + 0.5) * bin_mm
    z = 5.0 * np.exp(-((y - 40) / 12) ** 2) + 22.0 * np.exp(-(y / 9) ** 2)
    z += 6.0 * np.exp(-((y + 20) / 4) ** 2) + 6.0 * np.exp(-((y + 28) / 4) ** 2)
    z -= 2.0 * np.exp(-((y + 38) / 5) ** 2)
    z += 7.0 * np.exp(-((y + 48) / 7) ** 2)
    if crease:
        z -= np.clip(1.5 - 1.5 * np.abs(y + 24) / 1.2, 0.0, None)
    valid = ~((y < -8) & (y > -14))  # the camera does not see under the nose
    return y, np.where(valid, z, np.nan), valid


def test_profile_finds_the_nose_tip_and_the_lips_line(rc):
    from facefit.register.profile import profile_landmarks

    y, z, valid = synthetic_profile()
    for guess in (0.0, -15.0, 12.0):  # a fit that is off by a feature or so still finds them
        found = profile_landmarks(y, z, valid, guess, rc)
        assert abs(found["prn"][0]) <= 0.5
        assert abs(found["sto"][0] + 24.0) <= 0.5, found
    # no crease (an open mouth's hole, or lips that do not meet): no stomion, not the chin-lip hollow
    y, z, valid = synthetic_profile(crease=False)
    found = profile_landmarks(y, z, valid, 0.0, rc)
    assert "sto" not in found and abs(found["prn"][0]) <= 0.5


def test_every_crease_that_may_be_the_lips_line_is_a_candidate(rc):
    """A second, deeper crease above the lips (where the columella meets the upper lip): the deepest is
    sto, and the lips' line stays a candidate for the re-fit even when it is shallower than
    profile_notch_min_mm; a crease shallower than profile_sto_other_min_mm is none."""
    from facefit.register.profile import crease_candidates, profile_landmarks

    y, z, valid = synthetic_profile()
    deeper = z - np.clip(2.5 - 2.5 * np.abs(y + 16) / 1.2, 0.0, None)
    found = profile_landmarks(y, deeper, valid, 0.0, rc)
    assert abs(found["sto"][0] + 16.0) <= 0.5
    assert [round(c[0] / 2) * 2 for c in found["sto_candidates"]] == [-16, -24]
    # the lips' line 0.15 mm deep: not deep enough to be sto alone, but still a candidate after the deepest
    shallow = np.where(valid, z + np.clip(1.35 - 1.35 * np.abs(y + 24) / 1.2, 0.0, None), np.nan)
    shallow = shallow - np.clip(2.5 - 2.5 * np.abs(y + 16) / 1.2, 0.0, None)
    cands = crease_candidates(y, shallow, valid, 0.0, rc)
    assert len(cands) == 2 and abs(cands[0][0] + 16.0) <= 0.5 and abs(cands[1][0] + 24.0) <= 0.5
    # without the deep one, that shallow crease alone is no stomion
    alone = np.where(valid, z + np.clip(1.35 - 1.35 * np.abs(y + 24) / 1.2, 0.0, None), np.nan)
    assert crease_candidates(y, alone, valid, 0.0, rc) == []


def test_the_chin_is_found_below_the_chin_lip_hollow_and_not_where_it_is_cut_off(rc):
    """The synthetic profile's chin bulges at y = -48 below the hollow at -38: that is pg, whatever the
    lower lip's height; cut off at -46 (a face mask), the front-most point left is the window's edge,
    and no pg is given."""
    from facefit.register.profile import chin_point, profile_landmarks

    y, z, valid = synthetic_profile()
    found = profile_landmarks(y, z, valid, 0.0, rc)
    assert abs(found["pg"][0] + 48.0) <= 1.0, found
    cut = valid & (y > -46.0)
    assert chin_point(y, np.where(cut, z, np.nan), cut, found["sto"][0], rc) is None


@pytest.fixture(scope="module")
def full_scan(facefit_home, tmp_path_factory):
    """One full-resolution make-db scan (the lips' line needs the scanner's 0.6 mm rows), its truth
    similarity and landmarks."""
    import json

    from facefit.cli import main
    from facefit.generic import load_generic_head
    from facefit.io import read_mesh, read_scan

    db = tmp_path_factory.mktemp("profile_db") / "db"
    assert main(["make-db", "--out", str(db), "--n", "1", "--seed", "77", "--workers", "1", "--resolution", "full"]) == 0
    sid = sorted(p.name for p in (db / "scans").iterdir())[0]
    scan, _ = read_scan(db / "scans" / sid / "scan.obj", units="mm")
    head = load_generic_head()
    idx = np.unique(np.concatenate([head.region(r) for r in ("eyes", "nose", "mouth", "chin")]))
    truth = read_mesh(db / "truth" / sid / "head.ply").vertices
    S = procrustes(head.vertices[idx], truth[idx], scale=True)
    lms = json.loads((db / "truth" / sid / "landmarks.json").read_text())["landmarks"]
    return scan, head, S, {n: np.asarray(p) for n, p in lms.items()}


def test_scan_profile_landmarks_match_the_truth(full_scan, rc):
    from facefit.register.profile import scan_profile_landmarks

    scan, head, S, truth = full_scan
    Sinv = np.linalg.inv(S)
    t = {n: apply_transform(Sinv, truth[n][None])[0] for n in ("n", "gn", "prn", "sto")}
    # the model's guesses a feature too low: the profile still finds the scan's own points
    guess = {n: p - [0.0, 12.0, 0.0] for n, p in t.items()}
    found = scan_profile_landmarks(scan.vertices, scan.faces, Sinv, guess, rc)
    assert {"prn", "sto"} <= set(found), found
    assert np.linalg.norm(found["prn"] - t["prn"]) < 4.0
    assert np.linalg.norm(found["sto"] - t["sto"]) < 4.0


def test_feature_refit_pulls_a_slid_fit_back(full_scan):
    from dataclasses import replace

    from facefit.config import load_config
    from facefit.register.config import fit_config
    from facefit.register.fit import fit_prior, profile_refit
    from facefit.register.local import ScanSurface
    from facefit.register.shape_prior import load_shape_prior

    fc = fit_config(load_config())
    scan, head, S, truth = full_scan
    surface = ScanSurface.build(scan)
    prior = load_shape_prior(head, fc.prior)
    vw = np.ones(head.n_vertices)
    sections = (fc.profile, fc.prior, fc.surface.bind_normal_deg)
    first = fit_prior(prior, head, surface, S, fc.prior, fc.surface.bind_normal_deg, 1.0, None, None, vw)
    lm = head.points("landmarks")
    # the same fit slid 12 mm down the face (its nose tip near the upper lip, its mouth on the chin)
    down = np.eye(4)
    down[:3, 3] = first.similarity[:3, :3] @ [0.0, -12.0, 0.0]
    slid = replace(first, vertices=apply_transform(down, first.vertices), similarity=down @ first.similarity,
                   mean_mm=np.inf)
    before = np.linalg.norm(slid.vertices[lm["sto"]] - truth["sto"])
    assert before > 8.0
    new, rep = profile_refit(prior, head, scan, surface, slid, *sections, None, vw)
    assert rep.refit, rep
    assert np.linalg.norm(new.vertices[lm["sto"]] - truth["sto"]) < 3.0
    assert np.linalg.norm(new.vertices[lm["prn"]] - truth["prn"]) < 3.0
    # a re-fit that fits the scan worse than the fit it would replace is not kept
    kept, rep = profile_refit(prior, head, scan, surface, replace(slid, mean_mm=0.0), *sections, None, vw)
    assert rep.check.off and not rep.refit and np.array_equal(kept.vertices, slid.vertices)
    # a fit that agrees with the profile is left alone
    same, rep = profile_refit(prior, head, scan, surface, first, *sections, None, vw)
    assert not rep.refit and not rep.check.anchor_sets and same is first
