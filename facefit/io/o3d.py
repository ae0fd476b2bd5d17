"""The formats Open3D reads and writes for facefit (no own code): STL, OFF (reading), ASCII PLY,
PCD, XYZ, point clouds.
"""
from __future__ import annotations

from pathlib import Path

from ..errors import FacefitError
from ..mesh import Mesh
from ..pipeline.cache import atomic_path


def read_o3d_mesh(path: Path) -> Mesh:
    import open3d as o3d

    geom = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False, print_progress=False)
    if len(geom.triangles) == 0:
        cloud = o3d.io.read_point_cloud(str(path))
        if len(cloud.points):
            return Mesh.from_o3d(cloud)
        raise FacefitError(f"{path} has no readable geometry: check or re-export it")
    if path.suffix.lower() == ".stl":
        geom.remove_duplicated_vertices()  # STL stores every triangle's corners separately
    return Mesh.from_o3d(geom)


def read_o3d_cloud(path: Path) -> Mesh:
    import open3d as o3d

    fmt = "xyz" if path.suffix.lower() == ".pts" else "auto"
    cloud = o3d.io.read_point_cloud(str(path), format=fmt)
    if len(cloud.points) == 0:
        raise FacefitError(f"{path} has no readable points: check or re-export it")
    return Mesh.from_o3d(cloud)


def write_o3d_mesh(path: Path, mesh: Mesh) -> list[Path]:
    import open3d as o3d

    geom = mesh.to_o3d()
    ext = path.suffix.lower()
    if ext == ".stl":
        geom.compute_triangle_normals()
    geom.textures = []  # STL/OFF carry no texture or uv
    geom.triangle_uvs = o3d.utility.Vector2dVector()
    with atomic_path(path) as tmp:
        ok = o3d.io.write_triangle_mesh(
            tmp, geom, write_ascii=False, write_vertex_normals=False,
            write_vertex_colors=mesh.vertex_colors is not None, write_triangle_uvs=False,
            print_progress=False,
        )
        if not ok:
            raise FacefitError(f"Open3D could not write {path}: check the folder is writable")
    return [path]


def write_o3d_cloud(path: Path, mesh: Mesh) -> list[Path]:
    import open3d as o3d

    cloud = Mesh(mesh.vertices, vertex_colors=mesh.vertex_colors).to_o3d()
    with atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(tmp, cloud, write_ascii=path.suffix.lower() == ".xyz", print_progress=False):
            raise FacefitError(f"Open3D could not write {path}: check the folder is writable")
    return [path]

