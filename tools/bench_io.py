"""Readers and writers: facefit's own (numpy) against the libraries that could do the job.

    python tools/make_db.py --out /tmp/bench_io_db --n 1        # one full-resolution scan (OBJ + PNG)
    python tools/register.py /tmp/bench_io_db --workers 1       # its fit (binary PLY)
    python tools/bench_io.py /tmp/bench_io_db

For the scan's OBJ (and the scan written as binary PLY and GLB) and the fit's PLY it prints, per reader or
writer, the best wall-clock seconds of --repeat runs and what it keeps: vertices (a reader that
splits vertices on uv seams or drops uv shows it here), per-vertex uv, the texture. Libraries:
Open3D (installed with facefit), trimesh, meshio and pygltflib (`pip install 'facefit[bench]'`);
a missing one is reported and left out.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def best_of(fn, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _own_read(path: Path):
    from facefit.io.meshes import read_mesh_raw

    mesh, _meta = read_mesh_raw(path)
    return mesh.n_vertices, len(mesh.faces), mesh.uv is not None, mesh.texture is not None


def _o3d_read(path: Path):
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False)
    # Open3D keeps uv per triangle corner (triangle_uvs), not per vertex
    return len(m.vertices), len(m.triangles), False, len(m.textures) > 0


def _trimesh_read(path: Path):
    import trimesh

    m = trimesh.load(str(path), process=False, force="mesh")
    uv = getattr(m.visual, "uv", None)
    tex = getattr(getattr(m.visual, "material", None), "image", None)
    return len(m.vertices), len(m.faces), uv is not None, tex is not None


def _meshio_read(path: Path):
    import meshio

    m = meshio.read(str(path))
    faces = sum(len(c.data) for c in m.cells if c.type == "triangle")
    uv = any(k.lower().startswith(("obj:vt", "texture", "uv", "s")) for k in m.point_data)
    return len(m.points), faces, uv, False


def _pygltflib_read(path: Path):
    import pygltflib

    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob()
    prim = g.meshes[0].primitives[0]
    acc = g.accessors[prim.attributes.POSITION]
    view = g.bufferViews[acc.bufferView]
    v = np.frombuffer(blob, np.float32, acc.count * 3, view.byteOffset + (acc.byteOffset or 0))
    ia = g.accessors[prim.indices]
    return len(v) // 3, ia.count // 3, prim.attributes.TEXCOORD_0 is not None, bool(g.images)


def _writers(mesh, tmp: Path, ext: str):
    """{name: zero-argument writer} for one format."""
    out = {}

    def own():
        from facefit.io import write_mesh

        write_mesh(tmp / f"own{ext}", mesh)

    out["facefit"] = own
    try:
        import open3d as o3d

        om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces))
        out["open3d"] = lambda: o3d.io.write_triangle_mesh(str(tmp / f"o3d{ext}"), om, write_ascii=False)
    except ImportError:
        pass
    try:
        import trimesh

        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        if mesh.uv is not None:
            tm.visual = trimesh.visual.TextureVisuals(uv=mesh.uv)
        out["trimesh"] = lambda: tm.export(str(tmp / f"trimesh{ext}"))
    except ImportError:
        pass
    if ext != ".glb":
        try:
            import meshio

            mm = meshio.Mesh(mesh.vertices, [("triangle", mesh.faces)])
            out["meshio"] = lambda: meshio.write(str(tmp / f"meshio{ext}"), mm, **({"binary": True} if ext == ".ply" else {}))
        except ImportError:
            pass
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("db", help="a database folder with scans/s0000/scan.obj and fits/s0000/fit.ply")
    p.add_argument("--scan-id", default="s0000")
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    from facefit.io import read_mesh
    from facefit.pipeline.layout import DatabaseLayout

    layout = DatabaseLayout(args.db)
    obj = layout.scan_dir(args.scan_id) / "scan.obj"
    ply = layout.fit_dir(args.scan_id) / "fit.ply"
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        from facefit.io import write_mesh

        fit, scan = read_mesh(ply), read_mesh(obj)
        # the scan as binary PLY and GLB too (without its texture: trimesh would need Pillow to load it)
        scan_ply, scan_glb = tmp / "scan.ply", tmp / "scan.glb"
        write_mesh(scan_ply, scan.copy(texture=None))
        write_mesh(scan_glb, scan.copy(texture=None))
        readers = {"facefit": _own_read, "open3d": _o3d_read, "trimesh": _trimesh_read, "meshio": _meshio_read,
                   "pygltflib": _pygltflib_read}
        print(f"{'file':28s} {'reader':10s} {'seconds':>8s} {'vertices':>9s} {'faces':>8s} {'uv/vertex':>9s} {'texture':>7s}")
        for path in (obj, scan_ply, scan_glb, ply):
            for name, fn in readers.items():
                if name == "pygltflib" and path.suffix != ".glb":
                    continue
                try:
                    secs, (nv, nf, uv, tex) = best_of(lambda: fn(path), args.repeat)
                except ImportError as exc:
                    print(f"{path.name:28s} {name:10s} not installed ({exc.name})")
                    continue
                except Exception as exc:  # noqa: BLE001 - a library that cannot read the file is a result too
                    print(f"{path.name:28s} {name:10s} failed: {type(exc).__name__}: {str(exc)[:60]}")
                    continue
                print(f"{path.name + f' ({path.stat().st_size / 1e6:.1f} MB)':28s} {name:10s} {secs:8.3f} {nv:9d} "
                      f"{nf:8d} {str(uv):>9s} {str(tex):>7s}")
        print()
        print(f"{'mesh':28s} {'writer':10s} {'seconds':>8s}")
        for label, mesh in ((f"scan ({scan.n_vertices} v, uv)", scan), (f"fit ({fit.n_vertices} v)", fit)):
            for ext in (".obj", ".ply", ".glb"):
                for name, fn in _writers(mesh, tmp, ext).items():
                    try:
                        secs, _ = best_of(fn, args.repeat)
                    except Exception as exc:  # noqa: BLE001
                        print(f"{label + ' ' + ext:28s} {name:10s} failed: {type(exc).__name__}: {str(exc)[:60]}")
                        continue
                    print(f"{label + ' ' + ext:28s} {name:10s} {secs:8.3f}")


if __name__ == "__main__":
    main()
