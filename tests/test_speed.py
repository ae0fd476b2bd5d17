"""The start-up and per-fit shortcuts of `facefit fit` (docs/fit_speed.md): each must give what the
plain computation gives, and every cache must notice when what it was made from changes."""
from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def _mesh(seed: int = 0):
    """A small closed mesh (an icosphere-like blob from Open3D) as a facefit Mesh, mm."""
    import open3d as o3d

    from facefit.mesh import Mesh

    m = o3d.geometry.TriangleMesh.create_sphere(radius=80.0, resolution=20)
    v = np.asarray(m.vertices) * (1.0 + 0.1 * np.random.default_rng(seed).random((len(m.vertices), 1)))
    return Mesh(v, np.asarray(m.triangles, np.int64))


def test_sample_surface_area_cache_matches_and_follows_a_new_scan():
    from facefit.mesh import Mesh, face_normals
    from facefit.register import rigid

    mesh = _mesh(0)
    fn = face_normals(mesh.vertices, mesh.faces)
    rigid._AREAS.clear()
    first = rigid.sample_surface(mesh, 500, seed=3, face_normal=fn)
    assert rigid._AREAS["keys"][0] is mesh.vertices  # cached for this scan
    again = rigid.sample_surface(mesh, 500, seed=3, face_normal=fn)
    np.testing.assert_array_equal(first.points, again.points)
    # the plain computation (no cache: the triangles' own normals path draws the same faces and points)
    plain = rigid.sample_surface(mesh, 500, seed=3)
    np.testing.assert_array_equal(first.points, plain.points)
    # another scan (new arrays, other geometry): new areas, not the cached ones
    other = Mesh(mesh.vertices * np.array([1.0, 3.0, 1.0]), mesh.faces)
    fn2 = face_normals(other.vertices, other.faces)
    moved = rigid.sample_surface(other, 500, seed=3, face_normal=fn2)
    np.testing.assert_array_equal(moved.points, rigid.sample_surface(other, 500, seed=3).points)
    assert rigid._AREAS["keys"][0] is other.vertices
    np.testing.assert_allclose(rigid._AREAS["area"], rigid.triangle_areas(other.vertices, other.faces))
    # the same vertices with other face normals (another surface of them) is another key too
    rigid.sample_surface(other, 10, face_normal=fn2.copy())
    assert rigid._AREAS["keys"][2] is not fn2


def test_obj_vertex_uv_shortcut_equals_the_general_path():
    from facefit.io.obj import vertex_uv

    rng = np.random.default_rng(1)
    fv = rng.integers(0, 50, (80, 3))
    fv[fv == 7] = 8  # vertex 7 is in no face: its uv stays 0
    vt = rng.random((50, 2))
    uv, seams = vertex_uv(50, fv, vt, fv.copy())  # vt in vertex order: the shortcut
    ref = np.zeros((50, 2))
    ref[fv.ravel()] = vt[fv.ravel()]
    np.testing.assert_array_equal(uv, ref)
    assert seams == 0 and (uv[7] == 0).all()
    # a real seam: one corner of face 0 takes another texture coordinate
    vt2 = np.concatenate([vt, [[0.5, 0.5]]])
    ft = fv.copy()
    ft[0, 0] = 50
    uv2, seams2 = vertex_uv(50, fv, vt2, ft)
    assert seams2 >= 1 or (fv.ravel() == fv[0, 0]).sum() == 1


def test_obj_read_round_trip_keeps_uv(tmp_path):
    from facefit.io import read_mesh, write_mesh
    from facefit.mesh import Mesh

    mesh = _mesh(2)
    uv = np.random.default_rng(2).random((mesh.n_vertices, 2))
    write_mesh(tmp_path / "m.obj", Mesh(mesh.vertices, mesh.faces, uv=uv), units="mm")
    back = read_mesh(tmp_path / "m.obj")
    np.testing.assert_allclose(back.uv, uv, atol=1e-5)
    np.testing.assert_array_equal(back.faces, mesh.faces)


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(REPO),
                         env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_deferred_numpy_submodules_load_on_use():
    out = _run("import sys\n"
               "from facefit.deferred_imports import defer_numpy_submodules\n"
               "print(defer_numpy_submodules())\n"
               "import scipy.sparse, scipy.spatial\n"
               "import numpy as np\n"
               "np.median([3.0, 1.0, 2.0]); np.unique([2, 1, 2]); np.percentile(np.arange(9.0), 90)\n"
               "print('numpy.f2py.f2py2e' in sys.modules, 'numpy.ma.core' in sys.modules)\n"
               "import numpy.ma\n"
               "print(int(np.ma.masked_array([1, 2, 3], [0, 1, 0]).sum()))\n"
               "from numpy.testing import assert_array_equal\n"
               "assert_array_equal([1], [1]); print('numpy.ma.core' in sys.modules)\n")
    lines = out.splitlines()
    assert lines[0] == "['numpy.f2py', 'numpy.testing', 'numpy.ma']"
    assert lines[1] == "False False"  # scipy, np.median and np.unique did not load them
    assert lines[2] == "4" and lines[3] == "True"  # they work, loaded on first use


def test_plain_scipy_docstrings_keep_the_docstrings_and_restore_scipy():
    out = _run("from facefit.deferred_imports import plain_scipy_docstrings\n"
               "import scipy._lib._util as u, scipy._lib._array_api as a\n"
               "before = (u.FunctionDoc, a.FunctionDoc)\n"
               "with plain_scipy_docstrings():\n"
               "    import scipy.linalg, scipy.special\n"
               "print('Solve the equation' in scipy.linalg.solve.__doc__, len(scipy.special.gamma.__doc__) > 200)\n"
               "print((u.FunctionDoc, a.FunctionDoc) == before)\n")
    assert out.splitlines() == ["True True", "True"]


def test_shape_prior_cache_rebuilds_on_a_changed_config_or_a_broken_file(head):
    """The cache folder is keyed by the prior's settings: other settings, another folder (a rebuild);
    a damaged file in it is rebuilt, not read."""
    from facefit.config import load_config, section
    from facefit.register import shape_prior as sp

    base = replace(section(load_config(), "register.prior"), folders=("nose",))
    small, larger = replace(base, components=4), replace(base, components=6)
    sp._LOADED.clear()
    p4 = sp.load_shape_prior(head, small)
    path4 = next(iter(sp._LOADED))
    p6 = sp.load_shape_prior(head, larger)
    path6 = next(iter(sp._LOADED))
    assert path4 != path6 and path4.is_dir() and path6.is_dir()
    assert (p4.n_components, p6.n_components) == (4, 6)
    # a damaged cache file: rebuilt with the same content. (A new file in its place, as another program
    # would leave it: truncating the file in place would pull the pages from under p4's memory map.)
    basis4 = np.array(p4.basis)
    (path4 / "basis.npy").unlink()
    (path4 / "basis.npy").write_bytes(b"not a numpy file")
    sp._LOADED.clear()
    again = sp.load_shape_prior(head, small)
    assert again.n_components == 4
    np.testing.assert_array_equal(np.asarray(again.basis), basis4)
    assert np.load(path4 / "basis.npy").shape == basis4.shape
    # another generic head is another key as well, even one whose vertex sum is the same
    class Moved:
        n_vertices = head.n_vertices
        vertices = head.vertices.copy()
        weights = head.weights

    Moved.vertices[0, 0] += 1.0
    Moved.vertices[1, 0] -= 1.0
    key_moved = sp._prior_cache_path(Moved, small)
    assert key_moved != path4 == sp._prior_cache_path(head, small)
    sp._LOADED.clear()


@pytest.fixture(scope="module")
def head():
    from facefit.generic import load_generic_head

    return load_generic_head()


def test_face_and_vertex_normals_give_np_cross_and_add_at_bits():
    """The per-coordinate cross product and the bincount sums are the plain computation's bits."""
    from facefit.mesh import face_normals, vertex_normals

    mesh = _mesh(2)
    rng = np.random.default_rng(4)
    ragged = (rng.normal(size=(60, 3)) * 50.0, rng.integers(0, 60, (90, 3)))  # unused and repeated vertices
    for V, F in ((mesh.vertices, mesh.faces), ragged, (mesh.vertices.astype(np.float32), mesh.faces)):
        tri = V[F]
        plain = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        got = face_normals(V, F, unit=False)
        assert got.dtype == plain.dtype
        np.testing.assert_array_equal(got, plain)
        np.testing.assert_array_equal(face_normals(V, F), plain / np.maximum(
            np.linalg.norm(plain, axis=1, keepdims=True), 1e-300))
        vn = np.zeros_like(V)
        for k in range(3):
            np.add.at(vn, F[:, k], plain)
        vn = vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
        got = vertex_normals(V, F)
        assert got.dtype == vn.dtype
        np.testing.assert_array_equal(got, vn)


def test_background_read_returns_read_scans_arrays_and_errors(tmp_path):
    """The scan read in a forked child is read_scan's, array for array; its errors are raised here with
    their message; without a fork the scan is read in this process."""
    from facefit.errors import FacefitError
    from facefit.io import read_scan, write_mesh
    from facefit.io.background import BackgroundScan, read_scan_in_background

    mesh = _mesh(3)
    mesh.uv = np.random.default_rng(5).random((mesh.n_vertices, 2))
    path = tmp_path / "scan.obj"
    write_mesh(path, mesh, units="mm")
    want, want_info = read_scan(path, texture=False)
    reading = read_scan_in_background(path, texture=False)
    got, info = reading.result()
    assert reading.in_child and reading.seconds > 0
    for name in ("vertices", "faces", "uv"):
        a, b = getattr(want, name), getattr(got, name)
        assert a.dtype == b.dtype and a.flags.writeable == b.flags.writeable
        np.testing.assert_array_equal(a, b)
    assert info == want_info
    bad = tmp_path / "bad.obj"
    bad.write_text("not a mesh\n")
    with pytest.raises(FacefitError) as plain:
        read_scan(bad)
    with pytest.raises(FacefitError) as child:
        read_scan_in_background(bad).result()
    assert str(child.value) == str(plain.value)
    here = BackgroundScan(path, {"texture": False}, None, None)  # no fork: read on result()
    np.testing.assert_array_equal(here.result()[0].vertices, want.vertices)
    assert not here.in_child


def test_fit_command_exits_at_once_with_its_status(tmp_path):
    """`python -m facefit.cli` leaves through leave_now: output flushed, status kept (0, and 2 for bad input)."""
    env = {**__import__("os").environ, "PYTHONPATH": str(REPO)}
    ok = subprocess.run([sys.executable, "-m", "facefit.cli", "--version"], capture_output=True, text=True, env=env)
    assert ok.returncode == 0 and ok.stdout.startswith("facefit ")
    bad = subprocess.run([sys.executable, "-m", "facefit.cli", "fit", str(tmp_path / "none.obj"), "--out",
                          str(tmp_path / "out")], capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and "not found" in bad.stderr
    code = ("import atexit, sys\n"
            "atexit.register(lambda: print('atexit ran'))\n"
            "from facefit.cli import main\n"
            f"sys.argv = ['facefit', 'status', {str(tmp_path / 'no_db')!r}]\n"
            "main()\n"
            "print('not reached')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    # the command returned (an error, status 2): main() ended the process, after the atexit handlers
    assert out.returncode == 2 and "atexit ran" in out.stdout and "not reached" not in out.stdout, out.stderr
    assert "facefit status: error" in out.stderr


def test_topology_memo_hands_out_copies_and_follows_the_faces():
    """The generic head's Laplacian and adjacency are computed once per faces' content: equal to the
    plain computation, a copy each time (a caller's edit does not reach the next), another mesh's own."""
    from facefit import mesh as M

    m = _mesh(6)
    M._TOPOLOGY.clear()
    L = M.uniform_laplacian(m.n_vertices, m.faces)
    plain = M._uniform_laplacian(m.n_vertices, m.faces)
    assert (L != plain).nnz == 0 and len(M._TOPOLOGY) == 1
    L.data[:] = 7.0  # a caller's edit of its copy
    again = M.uniform_laplacian(m.n_vertices, m.faces.copy())  # the same content in another array: a hit
    assert (again != plain).nnz == 0 and len(M._TOPOLOGY) == 1
    A = M.vertex_adjacency(m.n_vertices, m.faces)
    assert (A != M._vertex_adjacency(m.n_vertices, m.faces)).nnz == 0 and len(M._TOPOLOGY) == 2
    flipped = m.faces[:, [0, 2, 1]].copy()
    flipped[0] = [0, 1, 2]  # other faces: another entry, their own operator
    assert (M.uniform_laplacian(m.n_vertices, flipped) != M._uniform_laplacian(m.n_vertices, flipped)).nnz == 0
    assert len(M._TOPOLOGY) == 3
    assert (M.uniform_laplacian(m.n_vertices + 1, m.faces).shape == (m.n_vertices + 1,) * 2)  # the size is in the key


def test_cleanup_made_while_reading_gives_the_same_fit(small_db, tmp_path):
    """The fit command's child reads and cleans the scan (io.background's next step): fit_scan with that
    cleanup equals fit_scan cleaning it itself, bit for bit; a failing next step leaves `then` None."""
    from facefit.cleanup import clean_for_fit
    from facefit.config import load_config
    from facefit.io import read_scan
    from facefit.io.background import read_scan_in_background
    from facefit.register.config import fit_config
    from facefit.register.fit import fit_scan

    cfg = load_config()
    fc = fit_config(cfg)
    path = small_db / "scans" / "s0000" / "scan.obj"
    reading = read_scan_in_background(path, then=lambda m, i: clean_for_fit(m, fc.register.cleanup, fc.cleanup),
                                      texture=True)
    scan, _ = reading.result()
    assert reading.in_child and reading.then is not None and reading.then_seconds > 0
    here = clean_for_fit(scan, fc.register.cleanup, fc.cleanup)
    np.testing.assert_array_equal(reading.then.mesh.vertices, here.mesh.vertices)
    assert reading.then.report == here.report
    a = fit_scan(scan, cfg=cfg, cleaned=reading.then)
    b = fit_scan(read_scan(path)[0], cfg=cfg)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.uv, b.uv)
    assert a.report["cleanup"] == b.report["cleanup"]

    def broken(mesh, info):
        raise ValueError("no")

    failing = read_scan_in_background(path, then=broken, texture=False)
    failing.result()
    assert failing.then is None


def test_background_read_through_the_shared_file(tmp_path, monkeypatch):
    """Large arrays come back through an unlinked file in shared memory, mapped copy-on-write: the same
    arrays, writable, and no file left behind."""
    import os

    from facefit.io import background, read_scan, write_mesh

    if background._shared_file() is None:
        pytest.skip("no shared-memory folder (/dev/shm) here")
    monkeypatch.setattr(background, "_SHARED_MIN_BYTES", 0)  # every result through the file
    mesh = _mesh(7)
    path = tmp_path / "scan.obj"
    write_mesh(path, mesh, units="mm")
    want, _ = read_scan(path, texture=False)
    assert want.vertices.flags.writeable
    before = {f for f in os.listdir("/dev/shm") if f.startswith("facefit-scan-")}
    reading = background.read_scan_in_background(path, texture=False)
    got, _ = reading.result()
    assert reading.in_child
    np.testing.assert_array_equal(got.vertices, want.vertices)
    np.testing.assert_array_equal(got.faces, want.faces)
    assert got.vertices.flags.writeable and type(got.vertices) is np.ndarray  # as read_scan's (pickle keeps the flag)
    got.vertices[0] += 1.0  # copy-on-write: the write stays in this process's copy
    assert {f for f in os.listdir("/dev/shm") if f.startswith("facefit-scan-")} == before


def test_load_fit_resources_loads_what_the_fit_uses():
    """The fit command's warm-up while its child reads: the generic head and the shape prior in their
    per-process caches, the steps' modules imported (OpenCV only with the colour evidence on)."""
    from facefit.config import load_config
    from facefit.generic import load_generic_head
    from facefit.register import shape_prior
    from facefit.register.fit import load_fit_resources

    cfg = load_config()
    load_fit_resources(cfg)
    assert load_generic_head.cache_info().currsize == 1 and len(shape_prior._LOADED) == 1
    for name in ("facefit.register.evidence", "facefit.register.profile", "facefit.register.hair", "cv2"):
        assert name in sys.modules


def test_connected_components_equal_scipys_labels():
    """mesh.connected_components (numpy, so that the reading process needs no SciPy) numbers the
    components as scipy.sparse.csgraph does, label for label: random triangle soups (many small
    pieces, isolated vertices) and a scan's mesh with its junk pieces."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components as scipy_cc

    from facefit.mesh import connected_components

    def reference(n, faces):
        rows = np.concatenate([faces[:, 0], faces[:, 1]])
        cols = np.concatenate([faces[:, 1], faces[:, 2]])
        g = sp.coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n)).tocsr()
        return scipy_cc(g, directed=False)[1]

    rng = np.random.default_rng(4)
    for n, m in ((50, 10), (2000, 700), (20000, 30000)):
        faces = rng.integers(0, n, (m, 3))
        np.testing.assert_array_equal(connected_components(n, faces), reference(n, faces))
    mesh = _mesh(2)
    # the sphere plus two shifted copies and 5 unused vertices: 3 pieces and 5 singletons
    k = mesh.n_vertices
    faces = np.concatenate([mesh.faces, mesh.faces + k, mesh.faces + 2 * k])
    faces = rng.permutation(faces)
    n = 3 * k + 5
    got = connected_components(n, faces)
    np.testing.assert_array_equal(got, reference(n, faces))
    assert got.max() + 1 == 3 + 5
    assert len(connected_components(4, np.zeros((0, 3), np.int64))) == 4


def test_deferred_texture_is_the_texture_read_scan_decodes(tmp_path):
    """read_scan(texture="defer") leaves the image unread and names it; attach_texture decodes the same
    pixels read_scan(texture=True) gives (OBJ + MTL and PLY's TextureFile); a scan without one stays as
    it is; the fit command's child reads that way, so it imports no OpenCV (nor SciPy for the cleanup)."""
    from facefit.io import read_scan, write_mesh
    from facefit.io.meshes import attach_texture

    mesh = _mesh(1)
    rng = np.random.default_rng(7)
    mesh.uv = rng.random((mesh.n_vertices, 2))
    mesh.texture = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
    for name in ("scan.obj", "scan.ply"):
        path = tmp_path / name
        write_mesh(path, mesh, units="mm")
        want, _ = read_scan(path, texture=True)
        lazy, info = read_scan(path, texture="defer")
        assert lazy.texture is None and Path(info["texture_file"]).is_file()
        np.testing.assert_array_equal(lazy.vertices, want.vertices)
        np.testing.assert_array_equal(attach_texture(lazy, info).texture, want.texture)
    bare = tmp_path / "bare.obj"
    write_mesh(bare, replace(mesh, texture=None, uv=None), units="mm")
    plain, info = read_scan(bare, texture="defer")
    assert "texture_file" not in info and attach_texture(plain, info) is plain
    heavy, _ = _read_and_clean_as_the_child(tmp_path / "scan.obj")
    assert heavy == "[]"


def _read_and_clean_as_the_child(path: Path) -> tuple[str, str]:
    """(the cv2, scipy and open3d modules imported, the cleaned mesh's highest z rounded to 0.1 mm) of
    reading and cleaning path as the fit command's reading process does, in a fresh interpreter."""
    code = ("import sys; from facefit.config import load_config; from facefit.register.fit_cmd import _cleanup_for_fit;"
            "import facefit.io as io; clean = _cleanup_for_fit(load_config()); before = set(sys.modules);"
            f"mesh, info = io.read_scan({str(path)!r}, texture='defer'); c = clean(mesh, info);"
            "new = set(sys.modules) - before;"
            "print(sorted(m for m in new if m.split('.')[0] in ('cv2', 'scipy', 'open3d')));"
            "print(c.mesh.vertices[:, 2].max().round(1))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=str(REPO))
    heavy, top = out.stdout.strip().splitlines()[-2:]
    return heavy, top


def test_bind_near_skips_only_vertices_that_cannot_bind():
    """shape_prior.bind_near asks the scan only for vertices that may lie within the distance limit
    (a vertex d from the scan, moved by r, is at least d - r from it): what binds, and where, is
    bind_vertices' exactly, and vertices far off the scan are not asked again."""
    from facefit.register import local
    from facefit.register.shape_prior import DistanceBounds, bind_near

    scan = _mesh(4)
    surface = local.ScanSurface.build(scan)
    rng = np.random.default_rng(3)
    # model vertices around the scan sphere: most within a few mm, a third 20-40 mm outside it
    d = rng.normal(size=(600, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    radius = np.where(rng.random(600) < 0.33, 110.0, 85.0) + rng.normal(0, 3, 600)
    V = d * radius[:, None]
    N = d
    nothing = DistanceBounds(V.copy(), np.full(len(V), -np.inf))
    c0, known = bind_near(surface, V, N, 10.0, 60.0, nothing)
    asked = []
    real = local.ScanSurface.closest

    def counting(self, points):
        asked.append(len(points))
        return real(self, points)

    for step in range(3):
        V = V + rng.normal(0, 0.7, V.shape)  # the fit's next update moves every vertex a little
        local.ScanSurface.closest = counting
        try:
            got, known = bind_near(surface, V, N, 10.0, 60.0, known)
        finally:
            local.ScanSurface.closest = real
        want = local.bind_vertices(surface, V, N, 10.0, 60.0)
        np.testing.assert_array_equal(got["bound"], want["bound"])
        ok = want["bound"]
        for key in ("point", "normal", "distance"):
            np.testing.assert_array_equal(got[key][ok], want[key][ok])
        assert np.isinf(got["distance"][~ok]).sum() > 0
    assert 0 < max(asked) < 0.8 * len(V)  # the far third is not asked again


def test_distance_bounds_from_the_scan_box_are_lower_bounds():
    """DistanceBounds.from_box: no vertex's bound exceeds its true distance to the scan, vertices far
    outside the box get large bounds (not asked), and a fit started from them is the fit without them."""
    from facefit.register import local
    from facefit.register.shape_prior import DistanceBounds

    scan = _mesh(4)
    surface = local.ScanSurface.build(scan)
    rng = np.random.default_rng(5)
    V = rng.uniform(-250, 250, (2000, 3))
    true = local.bind_vertices(surface, V, np.tile([0.0, 0.0, 1.0], (len(V), 1)), 1e9, 180.0)["distance"]
    b = DistanceBounds.from_box(V, *surface.bounding_box())
    assert (b.distance <= true + 1e-9).all()
    far = b.could_bind(V, 10.0)
    assert (~far).sum() > 0.5 * len(V) and (true[~far] > 10.0).all()


def test_comes_within_answers_as_a_kd_tree_does():
    """cleanup.comes_within (the near-piece test, without SciPy in most cases) against cKDTree on random
    sets near and far apart, at gaps from 1 to 100 mm."""
    from scipy.spatial import cKDTree

    from facefit.cleanup import comes_within

    rng = np.random.default_rng(11)
    answers = []
    for _ in range(200):
        Q = rng.normal(0, 50, (int(rng.integers(1, 3000)), 3))
        P = rng.normal(0, 5, (int(rng.integers(1, 500)), 3)) + rng.normal(0, 120, 3)
        gap = float(rng.uniform(1, 100))
        d, _ = cKDTree(Q).query(P, distance_upper_bound=gap)
        want = bool(np.isfinite(d).any())
        assert comes_within(P, Q, gap) == want
        answers.append(want)
    assert 0.2 < np.mean(answers) < 0.8  # both answers were tried


def test_the_reading_child_keeps_a_near_piece_without_scipy(tmp_path):
    """A small piece near the head (an ear seen apart) is kept and one far off is dropped by the fit's
    cleanup, and the reading process still imports no SciPy for it (0.2 s of its time)."""
    import open3d as o3d

    from facefit.io import write_mesh
    from facefit.mesh import Mesh

    head = _mesh(2)
    ear = o3d.geometry.TriangleMesh.create_sphere(radius=10.0, resolution=10)
    ev, ef = np.asarray(ear.vertices), np.asarray(ear.triangles, np.int64)
    parts = [(head.vertices, head.faces), (ev + [0.0, 0.0, 130.0], ef), (ev + [0.0, 0.0, 400.0], ef)]
    V, F, off = [], [], 0
    for v, f in parts:
        V.append(v)
        F.append(f + off)
        off += len(v)
    path = tmp_path / "pieces.ply"
    write_mesh(path, Mesh(np.concatenate(V), np.concatenate(F)), units="mm")
    assert _read_and_clean_as_the_child(path) == ("[]", "140.0")


def test_a_surface_built_with_threads_is_the_surface_built_in_line():
    """ScanSurface.build makes the boundary and the KD-tree in threads (facefit.threads): the border
    faces are the boundary's, the tree answers as a fresh one does, and a failing call's error reaches
    the caller of result()."""
    from scipy.spatial import cKDTree

    from facefit.mesh import boundary_vertex_mask
    from facefit.register import local
    from facefit.threads import in_thread

    scan = _mesh(5)
    scan = type(scan)(scan.vertices, scan.faces[scan.vertices[scan.faces].mean(1)[:, 2] < 40.0])  # an open cap: a rim
    surface = local.ScanSurface.build(scan)
    want = boundary_vertex_mask(scan.n_vertices, scan.faces)[scan.faces].any(1)
    assert want.any() and np.array_equal(surface.border_face, want)
    q = np.random.default_rng(0).normal(0, 60, (300, 3))
    np.testing.assert_array_equal(surface.vertex_tree().query(q)[1], cKDTree(scan.vertices).query(q)[1])

    def fails():
        raise ValueError("no such scan")

    with pytest.raises(ValueError, match="no such scan"):
        in_thread(fails).result()
    assert in_thread(sum, [1, 2, 3]).result() == 6


def test_pooled_fits_use_one_query_thread():
    """`facefit register` with 2+ workers fits with [register.rigid] query_workers = 1 in each process
    (the pool takes the cores); the key of a fit does not change with it."""
    from facefit.config import load_config
    from facefit.register.batch import _one_query_thread
    from facefit.register.config import fit_config

    cfg = load_config()
    assert fit_config(cfg).rigid.query_workers == -1
    assert fit_config(_one_query_thread(cfg)).rigid.query_workers == 1
    assert cfg["register"]["rigid"]["query_workers"] == -1  # the caller's configuration is not changed


def test_quadric_roughness_by_halves_is_the_same_as_in_one_piece():
    """roughness.local_quadric_rms fits each query's neighbourhood on its own: split in two threads
    (threads.by_halves) the figures are those of one call on all the queries."""
    from scipy.spatial import cKDTree

    from facefit.register.roughness import _quadric_rms, local_quadric_rms
    from facefit.threads import by_halves

    scan = _mesh(6)
    rng = np.random.default_rng(2)
    P = scan.vertices + rng.normal(0, 0.2, scan.vertices.shape)
    q = P[rng.choice(len(P), 1500)]
    tree = cKDTree(P)
    whole = _quadric_rms(P, q, 20, tree)
    np.testing.assert_array_equal(local_quadric_rms(P, q, 20, tree=tree), whole)
    np.testing.assert_array_equal(by_halves(lambda x: _quadric_rms(P, x, 20, tree), q, min_rows=2), whole)
    assert np.isfinite(whole).all() and (whole > 0).all()


def test_freed_memory_is_reused_without_new_page_faults():
    """cli.keep_freed_memory (the CLI's mallopt): arrays of 0.5-14 MB made and freed as a fit's (n, 3)
    temporaries are, reuse freed pages instead of faulting new ones in (glibc by default returns them)."""
    if not sys.platform.startswith("linux"):
        pytest.skip("glibc's malloc only")
    code = ("import resource, sys, numpy as np\n"
            "from facefit.cli import keep_freed_memory\n"
            "if sys.argv[1] == 'keep': keep_freed_memory()\n"
            "rng = np.random.default_rng(0)\n"
            "def cycle():\n"
            "    kept = []\n"
            "    for i in range(40):\n"
            "        a = np.ones(3 * int(rng.integers(20_000, 600_000)))\n"
            "        if i % 3 == 0: kept.append(a)\n"
            "        if len(kept) > 4: kept.pop(0)\n"
            "cycle()\n"
            "f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
            "cycle(); cycle()\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)\n")
    faults = {how: int(subprocess.run([sys.executable, "-c", code, how], capture_output=True, text=True, check=True,
                                      cwd=str(REPO)).stdout) for how in ("keep", "default")}
    assert faults["keep"] < 0.3 * faults["default"], faults


def test_batch_icp_in_two_halves_is_the_batch_in_one_piece(head):
    """rigid.batch_icp refines 4+ poses in two threads, each half on its own: the poses and scales are
    those of one batch (rigid._batch_icp), with a scale fit and without."""
    from facefit.config import load_config, section
    from facefit.register import rigid
    from facefit.register.config import RigidConfig

    cfg = section(load_config(), "register.rigid", RigidConfig)
    T = rigid.rigid_templates(head, cfg)
    rng = np.random.default_rng(4)
    scan = rigid.PointSet(T.head_surface.points * 1.05 + [3.0, -2.0, 5.0], T.head_surface.normals)
    h = 9
    Rs = rigid.rotation_from_vector(rng.normal(0, 0.15, (h, 3)))
    ts = rng.normal(0, 4, (h, 3))
    for scales, fit_scale in ((None, True), (np.ones(h), True), (np.full(h, 1.02), False)):
        split = rigid.batch_icp(T.coarse, scan, Rs, ts, 4, 20.0, cfg, scales, 1, None, 1.0, fit_scale)
        whole = rigid._batch_icp(T.coarse, scan, Rs, ts, 4, 20.0, cfg, scales, 1, None, 1.0, fit_scale)
        for a, b in zip(split, whole):
            assert (a is None) == (b is None)
            if a is not None:
                np.testing.assert_array_equal(a, b)
        assert not np.allclose(split[1], ts)  # the poses moved


def test_the_shape_prior_cache_is_the_same_whatever_the_blas_threads(tmp_path, facefit_home):
    """The shape prior is built on one BLAS thread: built with OPENBLAS_NUM_THREADS 1 or 2, the cached
    bases are the same bits (with 2 threads the SVD's moved them by up to 2e-7, and every later fit
    on that machine with them)."""
    code = ("from facefit.generic import load_generic_head\n"
            "from facefit.register.shape_prior import load_shape_prior, _prior_cache_path\n"
            "from facefit.register.config import fit_config\n"
            "from facefit.config import load_config\n"
            "fc = fit_config(load_config()); head = load_generic_head()\n"
            "load_shape_prior(head, fc.prior); print(_prior_cache_path(head, fc.prior))\n")
    built = {}
    for threads in ("1", "2"):
        home = tmp_path / f"home{threads}"
        home.mkdir()
        (home / "assets").symlink_to(facefit_home / "assets")
        env = {**os.environ, "FACEFIT_HOME": str(home), "OPENBLAS_NUM_THREADS": threads}
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=str(REPO), env=env)
        built[threads] = Path(out.stdout.strip().splitlines()[-1])
    for name in ("basis", "free_basis", "free_basis32"):
        np.testing.assert_array_equal(np.load(built["1"] / f"{name}.npy"), np.load(built["2"] / f"{name}.npy"))


def test_duplicate_triangles_by_one_key_equal_the_row_hash_answer():
    """cleanup.duplicate_triangles' one-key sort flags the triangles unique_rows flags: repeated in
    either orientation, the first copy kept."""
    from facefit.cleanup import duplicate_triangles, unique_rows

    rng = np.random.default_rng(8)
    faces = rng.integers(0, 500, (4000, 3))
    faces = np.concatenate([faces, faces[:300][:, ::-1], faces[100:200], faces[:50, [1, 2, 0]]])
    rng.shuffle(faces)
    first, _ = unique_rows(np.sort(faces, axis=1))
    want = np.ones(len(faces), bool)
    want[first] = False
    got = duplicate_triangles(faces)
    assert got.sum() >= 450 and np.array_equal(got, want)
