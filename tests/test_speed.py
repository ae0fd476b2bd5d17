"""The start-up and per-fit shortcuts of `facefit fit` (docs/fit_speed.md): each must give what the
plain computation gives, and every cache must notice when what it was made from changes."""
from __future__ import annotations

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
               "print('numpy.f2py.f2py2e' in sys.modules, 'numpy.ma.core' in sys.modules)\n"
               "import numpy as np, numpy.ma\n"
               "print(int(np.ma.masked_array([1, 2, 3], [0, 1, 0]).sum()))\n"
               "from numpy.testing import assert_array_equal\n"
               "assert_array_equal([1], [1]); print('numpy.ma.core' in sys.modules)\n")
    lines = out.splitlines()
    assert lines[0] == "['numpy.f2py', 'numpy.testing', 'numpy.ma']"
    assert lines[1] == "False False"  # scipy did not load them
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
