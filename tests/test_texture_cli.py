"""`facefit texture` / `facefit process` on simulated scans: cap removal, the files read back (OBJ with
its materials, GLB with embedded images, PLY colours), the ears as their own material, bad input."""
from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from facefit.cli import main


@pytest.fixture(scope="module")
def fitted(small_db, tmp_path_factory) -> tuple[Path, Path, Path]:
    """(scan.obj, its fit folder, its truth folder) of the small database's first scan."""
    sid = sorted(p.name for p in (small_db / "scans").iterdir())[0]
    scan = small_db / "scans" / sid / "scan.obj"
    out = tmp_path_factory.mktemp("fit") / sid
    assert main(["fit", str(scan), "--out", str(out)]) == 0
    return scan, out, small_db / "truth" / sid


@pytest.fixture(scope="module")
def textured(fitted, tmp_path_factory) -> Path:
    scan, fit_dir, _ = fitted
    out = tmp_path_factory.mktemp("tex") / "head"
    assert main(["texture", str(fit_dir), "--scan", str(scan), "--out", str(out)]) == 0
    return out


def test_texture_writes_every_file(textured):
    for name in ("head.obj", "head.mtl", "head_texture.png", "head.glb", "head_colours.ply", "texture.json",
                 "texture_seen.png"):
        assert (textured / name).is_file(), name
    rep = json.loads((textured / "texture.json").read_text())
    t = rep["texture"]
    assert t["width"] == 800 and t["height"] == 500
    assert t["seen_texels"] > 0 and t["filled_texels"] > 0
    assert not list(textured.parent.glob(".*tmp*"))  # the staging folder is gone


def test_cap_is_removed(fitted, textured):
    """The simulated bathing cap and hair: removed texels exist, and at most 0.5 % of the texels are
    left nearer the cap's or hair's colour than the true skin there."""
    from facefit.config import load_config
    from facefit.io import read_scan
    from facefit.register.fit import FitResult
    from facefit.texture.fill import ScanLookup, fill_texture
    from facefit.texture.head import bind_fit, texture_config
    from facefit.texture.measure import texture_figures

    scan_path, fit_dir, truth = fitted
    cfg = texture_config()
    scan, _ = read_scan(scan_path)
    fit = FitResult.load(fit_dir)
    lookup = ScanLookup.build(scan, scan.texture)
    binding = bind_fit(fit, lookup, scan.texture, cfg)
    tex = fill_texture(fit.vertices, fit.faces, binding, lookup, cfg)
    # the cap and hair are removed by the fit ([register.local] hair_from_colour, [register.hair]: unbound there)
    # or by the texture stage's own test: both count
    hair = fit.report.get("hair") or {}
    fit_unbound = (fit.report.get("hair_unbound") or {}).get("unbound", 0) + hair.get("unbound", 0)
    assert binding.removed.sum() + fit_unbound > 20 and tex.removed.sum() > 500
    fig = texture_figures(fit, tex, scan, truth, load_config()["scanner"], cfg)
    assert fig["cap_residue_pct"] <= 0.5
    # the same texture without cap removal keeps much of the cap: the measure can fail
    from dataclasses import replace

    keep = replace(cfg, eta=3.0, sigma_floor=1.0, scalp_opening_texels=0, cap_island_rounds=0)
    b2 = bind_fit(fit, lookup, scan.texture, keep)
    fig2 = texture_figures(fit, fill_texture(fit.vertices, fit.faces, b2, lookup, keep), scan, truth,
                           load_config()["scanner"], keep)
    assert fig2["cap_residue_pct"] > 2 * max(fig["cap_residue_pct"], 0.1)
    # the seen texels are the scan's colours: close to what the scan itself reaches against the albedo
    assert fig["psnr_seen"] > fig["psnr_scan"] - 1.5
    # the u seam: no stronger than the texture's own variation beside it
    assert fig["seam_step"] <= 1.5 * fig["seam_own"] + 0.5


def test_obj_reads_back_with_materials(textured):
    from facefit.generic import load_generic_head
    from facefit.io import read_mesh
    from facefit.texture.export import read_textured_obj

    head = load_generic_head()
    t = read_textured_obj(textured / "head.obj")
    assert t.materials[0] == "skin" and t.images["skin"].shape == (500, 800, 3)
    # the ear step (facefit.texture.ears): each ear its own material and image
    assert set(t.materials[1:]) <= {"ear_l", "ear_r", "eye_l", "eye_r"} and all(t.images[m].ndim == 3 for m in t.materials)
    assert {"eye_l", "eye_r"} <= set(t.materials)  # the eyes: a texture each (facefit.texture.eyes)
    assert len(t.vertices) == head.n_vertices and np.array_equal(t.faces, head.faces)
    assert (t.face_uv[..., 0] >= 0).all() and (t.face_uv[..., 0] < 1.5).all()
    # the generic reader takes it too (one uv per vertex there)
    m = read_mesh(textured / "head.obj")
    assert m.n_vertices == head.n_vertices and m.texture is not None
    ply = read_mesh(textured / "head_colours.ply")
    assert ply.vertex_colors is not None and ply.n_vertices == head.n_vertices
    assert ply.vertex_colors.std() > 0.01  # not one flat colour


def _glb_json(path: Path) -> tuple[dict, bytes]:
    data = path.read_bytes()
    assert data[:4] == b"glTF"
    n = struct.unpack("<I", data[12:16])[0]
    return json.loads(data[20:20 + n]), data[20 + n + 8:]


def test_glb_has_embedded_images(textured):
    import cv2
    import trimesh

    doc, binary = _glb_json(textured / "head.glb")
    assert len(doc["images"]) == len(doc["materials"]) >= 1
    for img in doc["images"]:
        view = doc["bufferViews"][img["bufferView"]]
        raw = np.frombuffer(binary, np.uint8, count=view["byteLength"], offset=view.get("byteOffset", 0))
        assert cv2.imdecode(raw, cv2.IMREAD_COLOR) is not None
    assert "uri" not in json.dumps(doc["images"])  # nothing outside the file
    scene = trimesh.load(textured / "head.glb")
    geoms = list(scene.geometry.values()) if hasattr(scene, "geometry") else [scene]
    assert sum(len(g.faces) for g in geoms) == 8524
    # Open3D's glTF reader (another implementation) finds the material's embedded image
    import open3d as o3d

    model = o3d.io.read_triangle_model(str(textured / "head.glb"))
    assert len(model.materials) == len(doc["materials"])
    img = np.asarray(model.materials[0].albedo_img)
    assert img.shape[:2] == (500, 800) and img.std() > 1


def test_ears_take_their_own_material(textured, tmp_path):
    """A minimal EarTexture (the ear step's contract): its faces get their own material and image."""
    from dataclasses import dataclass

    from facefit.generic import load_generic_head
    from facefit.texture.export import head_materials, read_textured_obj, write_textured_head
    from facefit.texture.fill import ear_faces

    @dataclass(frozen=True)
    class EarTexture:
        side: str
        faces: np.ndarray
        face_uv: np.ndarray
        image: np.ndarray
        report: dict

    head = load_generic_head()
    t = read_textured_obj(textured / "head.obj")
    on_ear = np.flatnonzero(ear_faces(head))
    half = on_ear[head.vertices[head.faces[on_ear]].mean(1)[:, 0] > 0]
    rng = np.random.default_rng(0)
    ear = EarTexture("l", half, rng.uniform(0, 1, (len(half), 3, 2)), np.full((64, 48, 3), 200, np.uint8), {})
    mats = head_materials(len(head.faces), t.face_uv, t.images["skin"], [ear])
    write_textured_head(tmp_path, t.vertices, t.faces, mats)
    back = read_textured_obj(tmp_path / "head.obj")
    assert back.materials == ["skin", "ear_l"]
    assert back.images["ear_l"].shape == (64, 48, 3)
    # the faces keep the generic head's order; the ear's faces take the ear's material and uv
    assert np.array_equal(back.faces, head.faces)
    assert np.array_equal(np.flatnonzero(back.face_material == 1), np.sort(half))
    assert np.allclose(back.face_uv[half], ear.face_uv, atol=1e-6)
    skin = np.setdiff1d(np.arange(len(head.faces)), half)
    assert np.allclose(back.face_uv[skin], t.face_uv[skin], atol=1e-6)
    doc, _ = _glb_json(tmp_path / "head.glb")
    assert [m["name"] for m in doc["materials"]] == ["skin", "ear_l"] and len(doc["images"]) == 2


def _run(argv, capsys):
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


def test_bad_input_is_refused_before_writing(fitted, tmp_path, capsys):
    scan, fit_dir, _ = fitted
    # a fit without texture coordinates
    bad_fit = tmp_path / "fit_no_uv"
    shutil.copytree(fit_dir, bad_fit)
    z = dict(np.load(bad_fit / "fit.npz"))
    z["uv"] = np.full_like(z["uv"], np.nan)
    np.savez(bad_fit / "fit.npz", **z)
    out = tmp_path / "o1"
    rc, err = _run(["texture", str(bad_fit), "--scan", str(scan), "--out", str(out)], capsys)
    assert rc == 2 and len(err) == 1 and "texture coordinates" in err[0] and not out.exists()

    # a scan without its colour image (the mtl gone): an error, or grey with a warning when configured
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(scan, bare / "scan.obj")
    out = tmp_path / "o2"
    rc, err = _run(["texture", str(fit_dir), "--scan", str(bare / "scan.obj"), "--out", str(out)], capsys)
    assert rc == 2 and len(err) == 1 and "colour image" in err[0] and not out.exists()
    cfg = tmp_path / "grey.toml"
    cfg.write_text('[texture]\nmissing_image = "grey"\n')
    rc, err = _run(["--config", str(cfg), "texture", str(fit_dir), "--scan", str(bare / "scan.obj"), "--out", str(out)],
                   capsys)
    assert rc == 0 and any("warning" in e for e in err) and (out / "head.glb").is_file()

    # a colour image of another size than the scan's pixel-grid uv address
    import cv2

    other = tmp_path / "other"
    other.mkdir()
    for f in scan.parent.iterdir():
        if f.name != ".key":
            shutil.copy(f, other / f.name)
    img = cv2.imread(str(other / "scan.png"))
    cv2.imwrite(str(other / "scan.png"), cv2.resize(img, (img.shape[1] * 2, img.shape[0])))
    out = tmp_path / "o3"
    rc, err = _run(["texture", str(fit_dir), "--scan", str(other / "scan.obj"), "--out", str(out)], capsys)
    assert rc == 2 and len(err) == 1 and "pixel grid" in err[0] and not out.exists()

    # an unreadable image
    (other / "scan.png").write_bytes(b"not a png")
    rc, err = _run(["texture", str(fit_dir), "--scan", str(other / "scan.obj"), "--out", str(out)], capsys)
    assert rc == 2 and len(err) == 1 and "not a readable image" in err[0] and not out.exists()

    # an existing output folder keeps its files when the texture fails
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "mine.txt").write_text("x")
    rc, err = _run(["texture", str(bad_fit), "--scan", str(scan), "--out", str(keep)], capsys)
    assert rc == 2 and sorted(p.name for p in keep.iterdir()) == ["mine.txt"]


def test_process_writes_fit_and_texture(fitted, tmp_path, capsys):
    scan, _, _ = fitted
    out = tmp_path / "proc"
    rc, err = _run(["process", str(scan), "--out", str(out)], capsys)
    assert rc == 0, err
    for name in ("fit.ply", "fit.npz", "landmarks.json", "report.json", "head.obj", "head.mtl", "head_texture.png",
                 "head.glb", "head_colours.ply", "texture.json"):
        assert (out / name).is_file(), name
    from facefit.register.fit import FitResult

    fit = FitResult.load(out)
    assert np.isfinite(fit.uv).all(1).sum() == fit.report["bound"] or fit.bound.sum() > 0
    # a scan without its colour image is refused before the fit runs
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(scan, bare / "scan.obj")
    rc, err = _run(["process", str(bare / "scan.obj"), "--out", str(tmp_path / "proc2")], capsys)
    assert rc == 2 and len(err) == 1 and not (tmp_path / "proc2").exists()


def test_given_ear_points_reach_the_ear_step(fitted, tmp_path, capsys):
    from facefit.io import read_scan
    from facefit.register.fit import FitResult
    from facefit.texture.ears import automatic_ear_points, write_ear_points

    scan_path, fit_dir, _ = fitted
    scan, _ = read_scan(scan_path)
    fit = FitResult.load(fit_dir)
    pts = tmp_path / "ears.json"
    write_ear_points(pts, automatic_ear_points(fit, scan, scan.texture.shape), scan.texture.shape)
    out = tmp_path / "with_points"
    rc, err = _run(["texture", str(fit_dir), "--scan", str(scan_path), "--out", str(out), "--ear-points", str(pts)], capsys)
    assert rc == 0, err
    rep = json.loads((out / "texture.json").read_text())["ears"]
    assert rep["done"] and any(r.get("points_given") for r in rep["reports"].values())
    bad = tmp_path / "bad.json"
    bad.write_text('{"points": {"ear_q_sa": [1, 2]}}')
    rc, err = _run(["texture", str(fit_dir), "--scan", str(scan_path), "--out", str(tmp_path / "no"),
                    "--ear-points", str(bad)], capsys)
    assert rc == 2 and len(err) == 1 and not (tmp_path / "no").exists()
