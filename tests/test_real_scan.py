"""The one real scan (tests/data/james: hair, stubble, a collar, a decimated faceted mesh, 68-point
markup) through `fit` and `process`: the fitted landmarks against the markup points that share their
Farkas definitions, the visible face bound, and the textured head's files. The bounds sit above what
was measured (docs/registration_ood.md: automatic crisp 10 at 2.14 mm, given 0.26-0.33 mm, 95 % of
the visible face bound) with a margin, so that a regression of a few millimetres fails."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

JAMES = Path(__file__).parent / "data" / "james"
CRISP = ("en_l", "en_r", "ex_l", "ex_r", "prn", "sn", "ch_l", "ch_r", "ls", "li")
GIVEN = ("en_l", "en_r", "ex_l", "ex_r", "prn", "sn", "ch_l", "ch_r")


@pytest.fixture(scope="module")
def markup() -> dict:
    from facefit.io.markup import markup_landmarks

    pts = np.asarray(json.loads((JAMES / "james.ljson").read_text())["groups"]["LJSON"]["landmarks"]["points"])
    return markup_landmarks(pts)[0]


def _crisp_error(fit_dir: Path, markup: dict) -> float:
    lm = json.loads((fit_dir / "landmarks.json").read_text())["landmarks"]
    return float(np.mean([np.linalg.norm(np.asarray(lm[n]) - markup[n]) for n in CRISP]))


def test_real_scan_automatic_fit(tmp_path, markup, facefit_home):
    from facefit.cli import main

    assert main(["fit", str(JAMES / "james.obj"), "--out", str(tmp_path / "fit")]) == 0
    report = json.loads((tmp_path / "fit" / "report.json").read_text())
    assert report["foldovers"] == 0
    assert report["visible_face_bound_fraction"] > 0.9
    assert _crisp_error(tmp_path / "fit", markup) < 3.0
    # the nose tip is Farkas' pronasale, as the markup's: 1.52 mm (the 16-degree apex before: 2.11)
    lm = json.loads((tmp_path / "fit" / "landmarks.json").read_text())["landmarks"]
    assert np.linalg.norm(np.asarray(lm["prn"]) - markup["prn"]) < 1.8
    assert {"n", "se"} <= set(json.loads((tmp_path / "fit" / "landmarks.json").read_text())["landmarks"])


def test_real_scan_given_points_and_process(tmp_path, markup, facefit_home):
    from facefit.cli import main

    given = tmp_path / "given.json"
    given.write_text(json.dumps({"units": "mm", "landmarks": {n: markup[n].tolist() for n in GIVEN}}))
    out = tmp_path / "head"
    assert main(["process", str(JAMES / "james.obj"), "--out", str(out), "--landmarks", str(given)]) == 0
    assert _crisp_error(out, markup) < 1.0
    for name in ("fit.ply", "fit.npz", "report.json", "landmarks.json", "head.obj", "head.mtl",
                 "head_texture.png", "head.glb", "head_colours.ply"):
        assert (out / name).is_file(), name
    mtl = (out / "head.mtl").read_text()
    assert "map_Kd head_texture.png" in mtl and "ear_l" in mtl and "ear_r" in mtl


def test_real_scan_with_noise_keeps_its_face_bound(facefit_home):
    """james subdivided twice (1.1 mm edges) with 0.1 mm of Gaussian noise along its normals (the draw
    that folded the most: tools/bench_real_noise.py's noisy_copy, seed 2): a dozen lip triangles flip, and
    the fold repair grew every earlier patch with each pass, re-filling the mouth and chin unbound (visible
    face 0.785). With only the folds still flipped growing their patch: 0.883 (noise-free 0.936)."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    from bench_real_noise import noisy_copy

    from facefit.config import load_config
    from facefit.io import read_scan
    from facefit.mesh import Mesh
    from facefit.register.decimate import subdivide_midpoint
    from facefit.register.fit import fit_scan

    scan, _ = read_scan(JAMES / "james.obj", units="mm")
    V, F, T = subdivide_midpoint(scan.vertices, scan.faces, scan.uv, 2)
    noisy = Mesh(noisy_copy(V, F, 0.1, seed=2), F, uv=T, texture=scan.texture)
    res = fit_scan(noisy, landmarks=None, cfg=load_config())
    assert res.report["scan_noise"]["sigma_mm"] == pytest.approx(0.1, rel=0.25)
    assert res.report["visible_face_bound_fraction"] > 0.85


def test_real_scan_with_noise_unpins_only_the_folding_points(markup, facefit_home):
    """james subdivided, 0.3 mm of noise (seed 0): pinning the colour and shape points folds the face
    (the repair re-fills 464 vertices holding them, 857 not, none without the pins), and the rule before
    unpinned every point:
    the prior's features, crisp 10 at 3.55 mm against the markup (2.0-2.2 on the draws that kept them).
    Unpinning only the points near the extra re-filled patch keeps the others pinned: 2.26 mm."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    from bench_real_noise import noisy_copy

    from facefit.config import load_config
    from facefit.io import read_scan
    from facefit.mesh import Mesh
    from facefit.register.decimate import subdivide_midpoint
    from facefit.register.fit import fit_scan

    scan, _ = read_scan(JAMES / "james.obj", units="mm")
    V, F, T = subdivide_midpoint(scan.vertices, scan.faces, scan.uv, 2)
    res = fit_scan(Mesh(noisy_copy(V, F, 0.3, seed=0), F, uv=T, texture=scan.texture), landmarks=None,
                   cfg=load_config())
    ev = res.report["evidence"]
    assert ev["pinned"] and ev["unpinned_points"]
    kept = set(ev["used"]) - set(ev["unpinned_points"])
    assert len(kept) >= 5 and "li" in kept, ev
    crisp = float(np.mean([np.linalg.norm(res.landmarks[n] - markup[n]) for n in CRISP]))
    assert crisp < 2.8, crisp
    assert res.report["foldovers"] == 0
