"""The whole demo on the registered test database (3 low-resolution scans), the texture stage over a
database and `synthesize --texture`. One demo run (a session fixture) serves every test here."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from facefit.cli import main

# three fits are too few for the default [model] min_fits; the test database's fits may be of low
# confidence (coarse scans), so none is left out
TEST_CONFIG = "[model]\nmin_fits = 3\nmin_confidence = 0.0\n"


@pytest.fixture(scope="session")
def demo_config(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("demo_cfg") / "demo.toml"
    p.write_text(TEST_CONFIG)
    return p


@pytest.fixture(scope="session")
def demo_run(registered_db, demo_config, tmp_path_factory):
    """(OUT, n scans, stdout) of `facefit demo` on a copy of the registered database."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("demo") / "out"
    shutil.copytree(registered_db, out / "db")
    n = len(list((registered_db / "scans").iterdir()))
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["--config", str(demo_config), "demo", "--out", str(out), "--n", str(n), "--resolution", "low",
                   "--workers", "1"])
    assert rc == 0, buf.getvalue()[-2000:]
    return out, n, buf.getvalue()


def _png(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path))
    assert img is not None, f"{path} is not a PNG"
    return img


def test_demo_runs_every_stage_and_draws_them(demo_run):
    out, n, stdout = demo_run
    summary = json.loads((out / "summary.json").read_text())
    stages = summary["stages"]
    assert set(stages) == {"assets", "generic head", "make-db", "register", "texture", "build-model", "eigenmeshes",
                           "mean texture", "synthesize", "morph", "pictures"}
    assert all(st["status"] == "ok" for st in stages.values()), stages
    counts = summary["catalog"]["stages"]
    assert counts["make-db"]["counts"] == {"cached": n} and counts["register"]["counts"] == {"cached": n}
    assert counts["texture"]["counts"] == {"ok": n} and counts["build-model"]["counts"] == {"ok": 1}
    assert f"register: {n} scans: 0 fitted, {n} already done" in stdout
    # the artifacts of each stage
    db = out / "db"
    assert all((db / "textures" / sid / f).is_file() for sid in ("s0000", "s0001", "s0002")
               for f in ("head.obj", "head_texture.png", "head.glb"))
    assert (db / "model" / "model.json").is_file()
    assert json.loads((db / "model" / "model.json").read_text())["examples"] == ["s0000", "s0001", "s0002"]
    synth = sorted(p.name for p in (out / "synthesized").iterdir())
    assert synth == ["average", "s0000_edited"]
    for name in synth:
        assert all((out / "synthesized" / name / f).is_file() for f in ("head.ply", "head.obj", "head_texture.png",
                                                                         "head.glb", "measurements.json"))
    edited = json.loads((out / "synthesized" / "s0000_edited" / "measurements.json").read_text())
    assert "nose.width" in edited["requested"]
    assert abs(edited["achieved"]["nose.width"] - edited["requested"]["nose.width"]) < 1.0
    assert len(list((out / "morph").glob("frame_[0-9][0-9][0-9].obj"))) == 6
    # the pictures: each drawn (not blank), the textured ones in colour
    assert summary["pictures"] == ["generic_head.png", "eigenmeshes.png", "scans_and_fits.png", "textured_heads.png",
                                   "synthesized.png", "morph.png"]
    size = 320
    for p in summary["pictures"]:
        img = _png(out / p)
        assert (img < 250).any(axis=2).mean() > 0.05, p
    heads = _png(out / "textured_heads.png")
    assert heads.shape[:2] == (size, 2 * n * size)
    assert np.abs(heads.astype(int)[..., 2] - heads[..., 0]).max() > 30  # skin colour, not grey
    assert _png(out / "morph.png").shape[:2] == (size, 6 * size)
    md = (out / "summary.md").read_text()
    assert "| morph | ok |" in md and "| texture | ok 3 |" in md


def test_a_second_demo_run_skips_what_is_done(demo_run, demo_config):
    out, n, _ = demo_run
    before = {p: p.stat().st_mtime_ns for p in (out / "synthesized" / "average" / "head.obj",
                                                 out / "db" / "model" / "model.json",
                                                 out / "morph" / "frame_000.obj",
                                                 out / "db" / "textures" / "s0001" / "head_texture.png")}
    assert main(["--config", str(demo_config), "demo", "--out", str(out), "--n", str(n), "--resolution", "low",
                 "--workers", "1"]) == 0
    stages = json.loads((out / "summary.json").read_text())["stages"]
    for name in ("build-model", "eigenmeshes", "mean texture", "synthesize", "morph"):
        assert stages[name]["status"] == "cached", (name, stages[name])
    assert "(0 made, 3 cached)" in stages["texture"]["note"]
    assert {p: p.stat().st_mtime_ns for p in before} == before


def test_texture_database_records_a_scan_without_image_and_does_the_others(registered_db, tmp_path, capsys):
    from facefit.pipeline.catalog import Catalog

    db = tmp_path / "db"
    shutil.copytree(registered_db, db)
    for png in (db / "scans" / "s0000").glob("*.png"):  # the first scan loses its colour image
        png.unlink()
    assert main(["texture", str(db), "--workers", "1"]) == 1
    out = capsys.readouterr().out
    assert "texture: 3 items, 2 ok, 0 cached, 1 failed" in out
    cat = Catalog(db)
    failed = cat.latest("texture", "s0000")
    assert failed["status"] == "failed" and "colour image" in failed["error"] and "\n" not in failed["error"]
    assert not (db / "textures" / "s0000").exists()
    for sid in ("s0001", "s0002"):
        assert cat.latest("texture", sid)["status"] == "ok"
        assert (db / "textures" / sid / "head.obj").is_file() and (db / "textures" / sid / "texture.json").is_file()
    # again: the done ones are cached, the failed one is tried again (and fails again)
    assert main(["texture", str(db), "--workers", "1"]) == 1
    assert "texture: 3 items, 0 ok, 2 cached, 1 failed" in capsys.readouterr().out


def test_texture_of_one_fit_still_needs_scan_and_out(registered_db, capsys):
    assert main(["texture", str(registered_db / "fits" / "s0000")]) == 2
    assert "needs --scan SCAN and --out DIR" in capsys.readouterr().err
    assert main(["texture", str(registered_db), "--out", "x"]) == 2
    assert "is a database" in capsys.readouterr().err


def test_synthesize_with_a_texture_writes_a_textured_head(demo_run, tmp_path, capsys):
    from facefit.texture.export import read_textured_obj

    out, _, _ = demo_run
    db, model = out / "db", out / "db" / "model"
    # the start person's own texture: used as it is
    a = tmp_path / "a"
    assert main(["synthesize", str(model), "--out", str(a), "--start", str(db / "fits" / "s0001"),
                 "--texture", str(db / "textures" / "s0001")]) == 0
    assert (a / "head_texture.png").read_bytes() == (db / "textures" / "s0001" / "head_texture.png").read_bytes()
    head = read_textured_obj(a / "head.obj")
    from facefit.io import read_mesh

    ply = read_mesh(a / "head.ply")
    assert np.allclose(head.vertices, ply.vertices, atol=1e-3)  # the textured head is the synthesised one
    # the database's mean texture: mean:DB and the textures folder give the same image
    b, c = tmp_path / "b", tmp_path / "c"
    assert main(["synthesize", str(model), "--out", str(b), "--texture", f"mean:{db}"]) == 0
    assert main(["synthesize", str(model), "--out", str(c), "--texture", str(db / "textures")]) == 0
    mean_b, mean_c = _png(b / "head_texture.png"), _png(c / "head_texture.png")
    assert np.array_equal(mean_b, mean_c)
    assert not np.array_equal(mean_b, _png(a / "head_texture.png"))
    assert {p.name for p in b.iterdir()} >= {"head.ply", "landmarks.json", "measurements.json", "head.obj", "head.mtl",
                                             "head_texture.png", "head.glb"}
    # a bad source is refused before any work, and nothing is written
    capsys.readouterr()
    assert main(["synthesize", str(model), "--out", str(tmp_path / "d"), "--texture", str(tmp_path / "none")]) == 2
    assert "--texture" in capsys.readouterr().err and not (tmp_path / "d").exists()
