"""The fit's confidence, its 'no face found' refusals and the input warnings shown on the screen."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest


@pytest.fixture(scope="module")
def quality_cfg():
    from facefit.config import load_config, section
    from facefit.register.config import QualityConfig

    return section(load_config(), "register.quality", QualityConfig)


def _quality(eyes: float, prn_mm=None, evidence=None):
    from facefit.register.fit import Quality

    return Quality(0.7, 0.2, 0.2, 0.5, 0, (), (), {}, np.eye(4), {"eyes": eyes, "nose": 0.8, "mouth": 0.7},
                   prn_mm, evidence)


def test_no_face_reason(quality_cfg):
    from facefit.register.fit import no_face_reason

    assert no_face_reason(_quality(0.7, 2.0, 0.6), quality_cfg) is None
    assert "eyes" in no_face_reason(_quality(0.1), quality_cfg)  # no eyes bound, no image to say otherwise
    assert "eyes" in no_face_reason(_quality(0.1, None, 0.1), quality_cfg)
    # a partial scan that binds few eye vertices but whose image shows eyes and lips is a face
    assert no_face_reason(_quality(0.1, None, 0.6), quality_cfg) is None
    # no nose where the fit has one, and the eyes or the colour image do not vouch for a face: refused
    assert "nose" in no_face_reason(_quality(0.5, 25.0, 0.6), quality_cfg)
    assert "nose" in no_face_reason(_quality(0.7, 25.0, 0.3), quality_cfg)
    assert "nose" in no_face_reason(_quality(0.7, 25.0, None), quality_cfg)
    # the profile alone refuses no face: eyes bound and seen in colour (2 of 186 good simulated scans,
    # fits good to 0.6-1.2 mm, had their midline profile's nose tip 22-23 mm off)
    assert no_face_reason(_quality(0.7, 25.0, 0.6), quality_cfg) is None


def test_confidence_falls_with_what_goes_with_worse_fits(quality_cfg):
    from facefit.register.fit import confidence

    pose = SimpleNamespace(score=0.3, runner_up_score=0.1)
    regions = {"eyes": 0.7, "nose": 0.8, "mouth": 0.7}
    clean = confidence(quality_cfg, pose, regions, 1.0, 0.25, 0.7, 0)
    assert clean["value"] == 1.0 and clean["level"] == "high" and clean["reasons"] == []
    loose = confidence(quality_cfg, pose, regions, 1.0, 0.7, 0.7, 0)
    looser = confidence(quality_cfg, pose, regions, 1.0, 0.9, 0.7, 0)
    assert 1.0 > loose["value"] > looser["value"] and looser["reasons"]
    ambiguous = confidence(quality_cfg, SimpleNamespace(score=0.3, runner_up_score=0.29), regions, 1.0, 0.25, 0.7, 0)
    assert ambiguous["value"] < 1.0 and any("ambiguous" in r for r in ambiguous["reasons"])
    weak_image = confidence(quality_cfg, pose, regions, 1.0, 0.25, 0.05, 0)
    assert weak_image["value"] >= quality_cfg.evidence_floor  # an image alone never zeroes it
    partial = confidence(quality_cfg, pose, dict(regions, eyes=0.35), 1.0, 0.25, None, 0)
    assert partial["value"] < 0.5 and partial["level"] != "high"


def test_input_warnings_name_unknown_and_dropped_landmarks():
    from facefit.register.notices import input_warnings

    lines = input_warnings({"landmarks_unknown": ["nosetip", "pogonion"], "landmarks_dropped_off_surface": {"gn": 51.2}})
    assert len(lines) == 2 and "nosetip" in lines[0] and "pogonion" in lines[0]
    assert "gn" in lines[1] and "51.2 mm" in lines[1]
    assert input_warnings({"landmarks_unknown": [], "landmarks_dropped_off_surface": {}}) == []


def test_a_plane_is_refused_as_no_face(tmp_path, capsys):
    """A flat plane fitted 'with confidence 0.0' before; now the command exits 2 with 'no face found'."""
    from facefit.cli import main
    from facefit.io import write_mesh
    from facefit.mesh import Mesh

    g = np.linspace(-110.0, 110.0, 90)
    X, Y = np.meshgrid(g, g)
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    n = len(g)
    i = (np.arange(n - 1)[None, :] + n * np.arange(n - 1)[:, None]).ravel()
    F = np.concatenate([np.stack([i, i + 1, i + n + 1], 1), np.stack([i, i + n + 1, i + n], 1)])
    write_mesh(tmp_path / "plane.ply", Mesh(V, F), units="mm")
    rc = main(["fit", str(tmp_path / "plane.ply"), "--out", str(tmp_path / "out"), "--units", "mm"])
    err = capsys.readouterr().err
    assert rc == 2 and "no face found" in err
    assert not (tmp_path / "out" / "fit.ply").exists()


def test_same_fit_bit_for_bit_whatever_the_blas_threads(small_db, tmp_path):
    """The same scan fitted in processes with OPENBLAS_NUM_THREADS=1 and 2 gives identical arrays."""
    import os
    import subprocess
    import sys

    scan = sorted((small_db / "scans").iterdir())[0] / "scan.obj"
    outs = []
    for threads in ("1", "2"):
        out = tmp_path / f"t{threads}"
        env = dict(os.environ, OPENBLAS_NUM_THREADS=threads)
        r = subprocess.run([sys.executable, "-m", "facefit.cli", "fit", str(scan), "--out", str(out)], env=env,
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        outs.append(np.load(out / "fit.npz"))
    for key in ("vertices", "uv", "bound", "distance", "scan_from_head"):
        assert np.array_equal(outs[0][key], outs[1][key], equal_nan=True), key
