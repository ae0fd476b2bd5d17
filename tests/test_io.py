"""facefit.io: mesh / point-cloud / landmark round trips, units, bad input, `facefit landmarks`."""
from __future__ import annotations

import numpy as np
import pytest

from facefit.cli import main
from facefit.errors import FacefitError
from facefit.io import (
    detect_units,
    landmarks_from_picks,
    landmarks_to_mm,
    read_landmarks,
    read_scan,
    write_landmarks,
    write_mesh,
)
from facefit.mesh import Mesh


def head_ellipsoid(resolution: int = 24, seed: int = 0) -> Mesh:
    """A head-sized ellipsoid (160 x 220 x 190 mm) with per-vertex uv, colours and a texture."""
    import open3d as o3d

    s = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution)
    v = np.asarray(s.vertices) * [80.0, 110.0, 95.0] + [1.5, 160.0, 10.0]
    rng = np.random.default_rng(seed)
    return Mesh(
        v,
        np.asarray(s.triangles),
        uv=rng.random((len(v), 2)),
        vertex_colors=rng.random((len(v), 3)),
        texture=rng.integers(0, 256, (52, 36, 3), dtype=np.uint8),
    )


# ------------------------------------------------------------------------------------------ meshes


def test_obj_round_trip_uv_texture(tmp_path):
    m = head_ellipsoid()
    written = write_mesh(tmp_path / "scan.obj", m)
    assert {p.name for p in written} == {"scan.obj", "scan.mtl", "scan.png"}
    r, info = read_scan(tmp_path / "scan.obj")
    assert info["format"] == "obj" and info["units"] == "mm" and info["scale_to_mm"] == 1.0
    assert np.array_equal(r.faces, m.faces)
    assert np.abs(r.vertices - m.vertices).max() <= 5e-7
    assert np.abs(r.uv - m.uv).max() <= 5e-8
    assert np.abs(r.vertex_colors - m.vertex_colors).max() <= 5e-5
    assert r.texture is not None and np.array_equal(r.texture, m.texture)
    # no temp files left beside the artifacts
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.mtl", "scan.obj", "scan.png"]


def test_obj_written_in_metres_reads_back_in_mm(tmp_path):
    m = head_ellipsoid()
    write_mesh(tmp_path / "m.obj", m, units="m")
    raw = (tmp_path / "m.obj").read_text().splitlines()
    first_v = next(s for s in raw if s.startswith("v "))
    assert abs(float(first_v.split()[1]) - m.vertices[0, 0] / 1000.0) < 1e-9
    r, info = read_scan(tmp_path / "m.obj")
    assert info["units"] == "m" and info["units_source"] == "file"
    assert np.abs(r.vertices - m.vertices).max() <= 1e-5


def test_obj_from_other_writers_polygons_and_separate_uv_indices(tmp_path):
    # a quad, separate vt indices, negative indices, comments, CRLF line ends
    text = (
        "# other tool\r\nmtllib missing.mtl\r\n"
        "v 0 0 0\r\nv 100 0 0\r\nv 100 200 0\r\nv 0 200 150 # trailing comment\r\n"
        "vt 0.5 0.5\r\nvt 0 0\r\nvt 1 0\r\nvt 1 1\r\nvt 0 1\r\n"
        "f 1/2 2/3 3/4 4/5\r\nf -4/-4 -2/-2 -1/-1\r\n"
    )
    (tmp_path / "q.obj").write_text(text)
    r, info = read_scan(tmp_path / "q.obj", units="mm")
    assert r.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 2, 3]]
    assert np.allclose(r.vertices[3], [0, 200, 150])
    assert np.allclose(r.uv[1], [1, 0])
    assert r.texture is None and any("missing.mtl" in w for w in info["warnings"])


@pytest.mark.parametrize("ext", [".ply", ".glb"])
def test_binary_round_trip_keeps_uv_colours_texture(tmp_path, ext):
    m = head_ellipsoid()
    write_mesh(tmp_path / f"s{ext}", m)
    r, info = read_scan(tmp_path / f"s{ext}")
    assert info["units_source"] == "file"
    assert np.array_equal(r.faces, m.faces)
    tol = 0.0 if ext == ".ply" else 2e-5  # GLB stores float32
    assert np.abs(r.vertices - m.vertices).max() <= tol * 300 + 1e-12
    assert np.abs(r.uv - m.uv).max() <= 1e-6
    assert np.abs(r.vertex_colors - m.vertex_colors).max() <= 1 / 255 if ext == ".ply" else 1e-6
    assert np.array_equal(r.texture, m.texture)


@pytest.mark.parametrize("ext", [".stl", ".off"])
def test_geometry_only_formats_round_trip(tmp_path, ext):
    m = head_ellipsoid().copy(uv=None, texture=None, vertex_colors=None)
    write_mesh(tmp_path / f"s{ext}", m)
    r, info = read_scan(tmp_path / f"s{ext}")
    assert info["units"] == "mm" and info["units_source"] == ("file" if ext == ".off" else "detected")
    assert r.n_vertices == m.n_vertices and len(r.faces) == len(m.faces)
    # same triangles up to vertex order: compare sorted triangle centroids
    c0 = np.sort(m.vertices[m.faces].mean(1).round(3), axis=0)
    c1 = np.sort(r.vertices[r.faces].mean(1).round(3), axis=0)
    assert np.abs(c0 - c1).max() < 2e-3


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".xyz"])
def test_point_cloud_round_trip(tmp_path, ext):
    m = head_ellipsoid()
    cloud = Mesh(m.vertices, vertex_colors=None if ext == ".xyz" else m.vertex_colors)
    write_mesh(tmp_path / f"c{ext}", cloud)
    r, info = read_scan(tmp_path / f"c{ext}", units="mm")
    assert r.is_point_cloud and r.n_vertices == cloud.n_vertices
    assert np.abs(r.vertices - cloud.vertices).max() < 1e-4
    if ext != ".xyz":
        assert np.abs(r.vertex_colors - cloud.vertex_colors).max() <= 1 / 255 + 1e-9


def test_write_is_atomic_on_failure(tmp_path):
    path = tmp_path / "s.ply"
    write_mesh(path, head_ellipsoid())
    before = path.read_bytes()
    bad = head_ellipsoid().copy(texture=np.zeros((4, 4), np.float32))  # not an RGB uint8 image
    with pytest.raises(FacefitError, match="texture"):
        write_mesh(path, bad)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.ply", "s.png"]


def test_large_obj_reads_and_writes_quickly_enough_to_be_usable(tmp_path):
    """180k vertices: a correctness check on a scan-sized file (the timing is printed, not asserted)."""
    import time

    m = head_ellipsoid(resolution=300)
    assert m.n_vertices > 170_000
    t0 = time.perf_counter()
    write_mesh(tmp_path / "big.obj", m)
    t1 = time.perf_counter()
    r, _ = read_scan(tmp_path / "big.obj")
    t2 = time.perf_counter()
    print(f"180k-vertex OBJ: write {t1 - t0:.3f} s, read {t2 - t1:.3f} s")
    assert np.array_equal(r.faces, m.faces) and np.abs(r.uv - m.uv).max() <= 5e-8


# ------------------------------------------------------------------------------------------ units


@pytest.mark.parametrize("units,scale", [("mm", 1.0), ("cm", 0.1), ("m", 0.001)])
def test_units_detected_from_head_size(tmp_path, units, scale):
    m = head_ellipsoid()
    assert detect_units(m.vertices * scale) == units
    # a file that does not declare its units (written by Open3D): detection decides, result in mm
    import open3d as o3d

    o3d.io.write_triangle_mesh(str(tmp_path / "s.off"), Mesh(m.vertices * scale, m.faces).to_o3d())
    r, info = read_scan(tmp_path / "s.off")
    assert info["units"] == units and info["units_detected"] and info["scale_to_mm"] == 1.0 / scale
    assert np.abs(r.vertices - m.vertices).max() < 1e-3  # Open3D writes OFF with 6 significant digits


def test_units_given_inconsistent_with_size(tmp_path):
    m = head_ellipsoid()
    import open3d as o3d

    o3d.io.write_triangle_mesh(str(tmp_path / "s.off"), Mesh(m.vertices * 0.001, m.faces).to_o3d())
    with pytest.raises(FacefitError, match=r"head in metres, not mm; pass --units m"):
        read_scan(tmp_path / "s.off", units="mm")
    r, info = read_scan(tmp_path / "s.off", units="m")
    assert info["units_source"] == "given" and np.abs(r.vertices - m.vertices).max() < 1e-3


def test_not_head_sized_in_auto_mode(tmp_path):
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(3.0, 3.0, 3.0)  # 3 mm, 3 cm or 3 m: never a head
    o3d.io.write_triangle_mesh(str(tmp_path / "box.off"), box)
    with pytest.raises(FacefitError, match="not head-sized"):
        read_scan(tmp_path / "box.off")
    r, _ = read_scan(tmp_path / "box.off", units="mm", check_size=False)
    assert r.n_vertices == 8


# ------------------------------------------------------------------------------------------ bad input


def test_bad_scan_inputs_give_one_line_errors(tmp_path):
    cases = {}
    cases["missing"] = (tmp_path / "nope.obj", "not found")
    (tmp_path / "empty.obj").write_bytes(b"")
    cases["empty"] = (tmp_path / "empty.obj", "is empty")
    (tmp_path / "scan.abc").write_text("v 0 0 0\n")
    cases["ext"] = (tmp_path / "scan.abc", "unknown extension")
    (tmp_path / "junk.obj").write_text("this is not a mesh\n")
    cases["junk obj"] = (tmp_path / "junk.obj", "no 'v' lines")
    (tmp_path / "junk.ply").write_bytes(b"\x00\x01garbage")
    cases["junk ply"] = (tmp_path / "junk.ply", "not a PLY file")
    (tmp_path / "badv.obj").write_text("v 1 2 x\nv 1 2 3\nf 1 2 1\n")
    cases["bad number"] = (tmp_path / "badv.obj", "not a readable OBJ")
    (tmp_path / "badf.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    cases["bad index"] = (tmp_path / "badf.obj", "missing vertices")
    m = head_ellipsoid()
    v = m.vertices.copy()
    v[5] = np.nan
    write_mesh(tmp_path / "nan.ply", Mesh(v, m.faces))
    cases["nan"] = (tmp_path / "nan.ply", "run `facefit clean")
    full = tmp_path / "t.ply"
    write_mesh(full, m)
    (tmp_path / "trunc.ply").write_bytes(full.read_bytes()[:-100])
    cases["truncated"] = (tmp_path / "trunc.ply", "truncated")
    for what, (path, message) in cases.items():
        with pytest.raises(FacefitError) as exc:
            read_scan(path)
        text = str(exc.value)
        assert message in text, (what, text)
        assert "\n" not in text and ":" in text, (what, text)


def test_nan_scan_can_be_read_for_cleanup(tmp_path):
    m = head_ellipsoid()
    v = m.vertices.copy()
    v[5] = np.inf
    write_mesh(tmp_path / "nan.ply", Mesh(v, m.faces))
    r, info = read_scan(tmp_path / "nan.ply", allow_nonfinite=True)
    assert np.isinf(r.vertices[5]).all() and info["units"] == "mm"


def test_write_mesh_bad_input(tmp_path):
    with pytest.raises(FacefitError, match="unknown extension"):
        write_mesh(tmp_path / "a.abc", head_ellipsoid())
    with pytest.raises(FacefitError, match="not known"):
        write_mesh(tmp_path / "a.obj", head_ellipsoid(), units="inch")
    with pytest.raises(FacefitError, match="point cloud"):
        write_mesh(tmp_path / "a.stl", Mesh(head_ellipsoid().vertices))


# ------------------------------------------------------------------------------------------ landmarks

LANDMARKS = {
    "prn": np.array([0.1, 170.25, 105.123456789012345]),
    "en_l": np.array([16.0, 185.0, 80.0]),
    "en_r": np.array([-16.0, 185.0, 80.0]),
    "sn": np.array([1e-17, 155.5, 95.0]),
}


@pytest.mark.parametrize("ext", [".json", ".pp", ".csv"])
def test_landmarks_round_trip_exact(tmp_path, ext):
    subset = {k: LANDMARKS[k] for k in ("sn", "prn", "en_r")}  # any subset, any order
    write_landmarks(tmp_path / f"l{ext}", subset, units="cm")
    got, units = read_landmarks(tmp_path / f"l{ext}")
    assert units == "cm"
    assert list(got) == list(subset)
    for k in subset:
        assert np.array_equal(got[k], subset[k])  # bit-exact
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"l{ext}"]


def test_landmark_files_from_other_tools(tmp_path):
    (tmp_path / "m.pp").write_text(
        '<!DOCTYPE PickedPoints>\n<PickedPoints>\n <DocumentData><DataFileName name="x.ply"/></DocumentData>\n'
        ' <point x="1.5" y="2" z="3" active="1" name="prn"/>\n <point x="9" y="9" z="9" active="0" name="sn"/>\n'
        "</PickedPoints>\n"
    )
    got, units = read_landmarks(tmp_path / "m.pp")
    assert units is None and list(got) == ["prn"] and np.allclose(got["prn"], [1.5, 2, 3])
    got, units = read_landmarks(tmp_path / "m.pp", units="m")
    assert units == "m"
    assert np.allclose(landmarks_to_mm(got, units)["prn"], [1500, 2000, 3000])
    (tmp_path / "b.json").write_text('{"prn": [1, 2, 3], "sn": [1, 2, 4]}')
    got, units = read_landmarks(tmp_path / "b.json")
    assert units is None and set(got) == {"prn", "sn"}


@pytest.mark.parametrize(
    "name,content,message",
    [
        ("dup.json", '{"units": "mm", "landmarks": {"prn": [1, 2, 3], "prn": [4, 5, 6]}}', "prn appears twice"),
        ("same.json", '{"units": "mm", "landmarks": {"prn": [1, 2, 3], "sn": [1, 2, 3]}}', "singular RBF"),
        ("nan.json", '{"units": "mm", "landmarks": {"prn": [NaN, 2, 3]}}', "NaN"),
        ("unit.json", '{"units": "inch", "landmarks": {"prn": [1, 2, 3]}}', "unknown units"),
        ("bad.json", '{"units": "mm", "landmarks": {"prn": [1, 2', "not valid JSON"),
        ("short.json", '{"units": "mm", "landmarks": {"prn": [1, 2]}}', "not three numbers"),
        ("dup.csv", "name,x,y,z\nprn,1,2,3\nprn,1,2,4\n", "prn appears twice"),
        ("hdr.csv", "a,b,c\nprn,1,2,3\n", "header"),
        ("num.csv", "name,x,y,z\nprn,1,two,3\n", "non-number"),
        ("bad.pp", "<PickedPoints><point x='1'", "not valid PickedPoints"),
        ("same.pp", '<PickedPoints><point x="1" y="2" z="3" name="a"/><point x="1" y="2" z="3" name="b"/>'
                    "</PickedPoints>", "landmarks a and b are at the same position"),
        ("empty.csv", "", "is empty"),
        ("lm.txt", "prn 1 2 3", "unknown extension"),
    ],
)
def test_bad_landmark_files(tmp_path, name, content, message):
    (tmp_path / name).write_text(content)
    with pytest.raises(FacefitError) as exc:
        read_landmarks(tmp_path / name)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_write_landmarks_refuses_bad_sets(tmp_path):
    with pytest.raises(FacefitError, match="same position"):
        write_landmarks(tmp_path / "l.json", {"a": [1, 2, 3], "b": [1.0, 2.0, 3.0]})
    with pytest.raises(FacefitError, match="not known"):
        write_landmarks(tmp_path / "l.json", LANDMARKS, units="ft")
    assert not (tmp_path / "l.json").exists()


def test_landmarks_from_picks():
    v = head_ellipsoid().vertices
    got = landmarks_from_picks(v, [10, 20], ["prn", "sn"])
    assert np.array_equal(got["prn"], v[10]) and np.array_equal(got["sn"], v[20])
    # fewer picks than names: --init fills the rest; picks override init
    got = landmarks_from_picks(v, [7], ["prn", "sn"], init={"prn": [0, 0, 0], "sn": [1, 1, 1]})
    assert np.array_equal(got["prn"], v[7]) and np.array_equal(got["sn"], [1, 1, 1])
    with pytest.raises(FacefitError, match="no point picked for sn"):
        landmarks_from_picks(v, [7], ["prn", "sn"])
    with pytest.raises(FacefitError, match="same position"):
        landmarks_from_picks(v, [7, 7], ["prn", "sn"])
    with pytest.raises(FacefitError, match="out of range"):
        landmarks_from_picks(v, [len(v)], ["prn"])


# ------------------------------------------------------------------------------------------ CLI


def test_landmarks_convert_cli(tmp_path, capsys):
    write_landmarks(tmp_path / "a.json", LANDMARKS, units="mm")
    assert main(["landmarks", "convert", str(tmp_path / "a.json"), str(tmp_path / "b.pp")]) == 0
    assert main(["landmarks", "convert", str(tmp_path / "b.pp"), str(tmp_path / "c.csv"), "--to-units", "m"]) == 0
    got, units = read_landmarks(tmp_path / "c.csv")
    assert units == "m" and np.allclose(got["prn"] * 1000.0, LANDMARKS["prn"])
    (tmp_path / "nounits.csv").write_text("name,x,y,z\nprn,1,2,3\n")
    assert main(["landmarks", "convert", str(tmp_path / "nounits.csv"), str(tmp_path / "d.json")]) == 2
    assert "pass --units" in capsys.readouterr().err
    assert main(["landmarks", "convert", str(tmp_path / "missing.json"), str(tmp_path / "d.json")]) == 2


def test_landmarks_edit_without_display_exits_2(tmp_path, monkeypatch, capsys):
    write_mesh(tmp_path / "s.obj", head_ellipsoid())
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    rc = main(["landmarks", "edit", str(tmp_path / "s.obj"), "--names", "prn,sn", "--out", str(tmp_path / "l.pp")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "needs a display" in err and "xvfb-run" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "l.pp").exists()


def test_landmark_groups_allow_aliases_across_groups(tmp_path):
    """Truth files list landmarks and feature points together; a feature point may share a landmark's vertex."""
    lm = {"al_l": [1.0, 2.0, 3.0], "prn": [0.0, 5.0, 9.0], "nose_08": [1.0, 2.0, 3.0]}
    groups = {"landmarks": ["al_l", "prn"], "feature_points": ["nose_08"]}
    write_landmarks(tmp_path / "t.json", lm, groups=groups)
    got, units = read_landmarks(tmp_path / "t.json")
    assert units == "mm" and set(got) == set(lm)
    from facefit.io import read_landmark_groups

    assert read_landmark_groups(tmp_path / "t.json") == groups
    assert main(["landmarks", "convert", str(tmp_path / "t.json"), str(tmp_path / "u.json")]) == 0
    assert read_landmark_groups(tmp_path / "u.json") == groups
    # within one group the same position is still an error
    with pytest.raises(FacefitError, match="same position"):
        write_landmarks(tmp_path / "v.json", lm, groups={"all": list(lm)})
    with pytest.raises(FacefitError, match="same position"):
        write_landmarks(tmp_path / "v.pp", lm)
