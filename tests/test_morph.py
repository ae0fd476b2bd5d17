"""facefit morph: two heads blended (geometry, textures), OBJ/PNG frames, animation, bad inputs."""
from __future__ import annotations

import numpy as np
import pytest

from facefit.errors import FacefitError


@pytest.fixture(scope="session")
def two_fits(small_db, tmp_path_factory):
    """Two `facefit fit` output folders of the small database's scans."""
    from facefit.cli import main

    root = tmp_path_factory.mktemp("morph_fits")
    out = []
    for scan_dir in sorted((small_db / "scans").iterdir())[:2]:
        d = root / scan_dir.name
        assert main(["fit", str(scan_dir / "scan.obj"), "--out", str(d)]) == 0
        out.append(d)
    return out


@pytest.fixture(scope="session")
def process_like(two_fits, tmp_path_factory):
    """A head folder as `facefit process` writes it: head.obj + head.mtl + head texture + two ear
    textures (MakeHuman layout for the head, the ear textures' own uv for the ears)."""
    import json

    from facefit.config import load_config, section
    from facefit.generic import load_generic_head
    from facefit.io import read_scan
    from facefit.register.fit import FitResult
    from facefit.texture.ears import ear_textures
    from facefit.texture.morph import fit_textured, write_textured_obj

    fit = FitResult.load(two_fits[1])
    report = json.loads((two_fits[1] / "report.json").read_text())
    scan, _ = read_scan(report["scan"]["path"])
    ears = ear_textures(fit, scan, scan.texture, section(load_config(), "texture.ears"))
    layout, images = fit_textured(fit, scan.texture, ears, (256, 256))
    head = load_generic_head()
    d = tmp_path_factory.mktemp("process") / "head"
    d.mkdir()
    write_textured_obj(d / "head.obj", fit.vertices, head.faces, layout, images, ["head.png", "ear_l.png", "ear_r.png"])
    return d, layout, images


def test_textured_obj_round_trip(process_like):
    from facefit.generic import load_generic_head
    from facefit.texture.export import read_textured_obj

    d, layout, images = process_like
    t = read_textured_obj(d / "head.obj")
    assert np.array_equal(t.faces, load_generic_head().faces) and t.materials == ["head", "ear_l", "ear_r"]
    np.testing.assert_allclose(t.face_uv, layout.face_uv, atol=1e-6)
    assert np.array_equal(t.face_material, layout.face_material)
    assert all(np.array_equal(t.images[n], b) for n, b in zip(t.materials, images))


def test_morph_fit_to_process(two_fits, process_like, tmp_path):
    from facefit.cli import main
    from facefit.generic import load_generic_head
    from facefit.register.fit import FitResult
    from facefit.texture.export import read_textured_obj
    from facefit.texture.morph import normalise_rigidly

    out = tmp_path / "m"
    assert main(["morph", str(two_fits[0]), str(process_like[0]), "--frames", "3", "--out", str(out)]) == 0
    for i in range(3):
        for name in (f"frame_{i:03d}.obj", f"frame_{i:03d}.mtl", f"frame_{i:03d}.png", f"frame_{i:03d}_ear_l.png"):
            assert (out / name).is_file(), name
    assert (out / "morph.gif").stat().st_size > 1000
    g = load_generic_head().vertices
    A = normalise_rigidly(FitResult.load(two_fits[0]).vertices, g)
    B = normalise_rigidly(FitResult.load(two_fits[1]).vertices, g)
    frames = [read_textured_obj(out / f"frame_{i:03d}.obj") for i in range(3)]
    (V0, V1, V2), names = [f.vertices for f in frames], frames[0].materials
    imgs0, imgs1, imgs2 = ([f.images[n] for n in names] for f in frames)
    np.testing.assert_allclose(V0, A, atol=1e-4)
    np.testing.assert_allclose(V2, B, atol=1e-4)
    np.testing.assert_allclose(V1, 0.5 * (A + B), atol=1e-4)
    # frame 2 is B's own texture (its layout is the morph's); frame 1 the texel-wise mean
    assert names == ["head", "ear_l", "ear_r"]
    assert all(np.array_equal(a, b) for a, b in zip(imgs2, process_like[2]))
    mid = (imgs0[1].astype(float) + imgs2[1].astype(float)) / 2
    assert np.abs(imgs1[1] - mid).max() <= 1.0


@pytest.mark.parametrize("case", ["missing", "frames", "topology", "not_a_head", "out_not_empty", "out_holds_input"])
def test_bad_inputs_exit_2_and_write_nothing(two_fits, tmp_path, case, capsys):
    from facefit.cli import main
    from facefit.io import write_mesh
    from facefit.mesh import Mesh

    a, b = str(two_fits[0]), str(two_fits[1])
    frames = "4"
    if case == "missing":
        b = str(tmp_path / "nope")
    elif case == "frames":
        frames = "1"
    elif case == "topology":
        other = tmp_path / "other"
        other.mkdir()
        write_mesh(other / "head.ply", Mesh(np.random.default_rng(0).normal(size=(50, 3)) * 50,
                                            np.array([[0, 1, 2], [2, 3, 4]])))
        b = str(other)
    elif case == "not_a_head":
        (tmp_path / "empty").mkdir()
        b = str(tmp_path / "empty")
    out = tmp_path / "out"
    if case == "out_not_empty":
        out.mkdir()
        (out / "keep.txt").write_text("mine")
    elif case == "out_holds_input":
        out = two_fits[0].parent
    before = sorted(p.name for p in out.iterdir()) if out.exists() else None
    assert main(["morph", a, b, "--frames", frames, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]
    if before is None:
        assert not out.exists()
    else:
        assert sorted(p.name for p in out.iterdir()) == before  # nothing lost, nothing added


def test_load_head_refuses_other_faces(two_fits, tmp_path):
    from facefit.generic import load_generic_head
    from facefit.io import write_mesh
    from facefit.mesh import Mesh
    from facefit.texture.morph import load_head

    head = load_generic_head()
    d = tmp_path / "syn"
    d.mkdir()
    write_mesh(d / "head.ply", Mesh(head.vertices, head.faces[::-1][:100]))
    with pytest.raises(FacefitError, match="generic topology"):
        load_head(d)
    write_mesh(d / "head.ply", Mesh(head.vertices, head.faces))
    assert load_head(d).kind == "synthesized"


def test_morph_fit_to_synthesized_head_mp4(two_fits, tmp_path):
    """A synthesised head (head.ply, vertex colours) morphs with a fit; the MP4 is written."""
    from facefit.cli import main
    from facefit.generic import load_generic_head
    from facefit.io import write_mesh
    from facefit.mesh import Mesh
    from facefit.texture.export import read_textured_obj

    head = load_generic_head()
    syn = tmp_path / "syn"
    syn.mkdir()
    colours = np.tile([0.9, 0.2, 0.1], (head.n_vertices, 1))
    write_mesh(syn / "head.ply", Mesh(head.vertices, head.faces, vertex_colors=colours))
    out = tmp_path / "m"
    assert main(["morph", str(two_fits[0]), str(syn), "--frames", "2", "--out", str(out), "--video", "mp4"]) == 0
    assert (out / "morph.mp4").stat().st_size > 1000 and not (out / "morph.gif").exists()
    t = read_textured_obj(out / "frame_001.obj")
    np.testing.assert_allclose(t.vertices, head.vertices, atol=1e-3)  # B is the generic head itself
    med = np.median(t.images[t.materials[0]].reshape(-1, 3), 0)
    assert med[0] > 200 and med[1] < 80  # B's red vertex colours, baked


def test_a_head_is_baked_into_a_texture_layout_as_the_texture_step_rasterises_it(facefit_home):
    """morph resamples a head into another's layout through cylinder.rasterize_face_uv, the texture
    step's own raster, with its rule where faces overlap in the cylinder (fill.overlap_priority: the
    outer sheet, not the ears or the mouth's inside): every texel of a facefit texture's layout takes
    the face the texture step gave it. (Before, the overlapping faces' order was left to the ray
    caster: lip-coloured triangles of the mouth's inside showed through the cheeks of a baked fit.)"""
    from facefit.texture.fill import texture_layout
    from facefit.texture.head import texture_config
    from facefit.texture.morph import Layout, _LazyRasters

    tl = texture_layout(texture_config())
    layout = Layout(tl.face_uv, np.zeros(len(tl.face_uv), np.int64), ("skin",), ((tl.width, tl.height),))
    face, bary, covered = _LazyRasters(layout)[0]
    assert covered.sum() == (tl.texel_face >= 0).sum() > 0
    assert np.array_equal(face, tl.texel_face)
    np.testing.assert_allclose(bary, tl.texel_bary, atol=1e-6)
