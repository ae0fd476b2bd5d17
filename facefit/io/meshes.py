"""Reading and writing meshes and point clouds by extension: the dispatch, units and checks.

`read_scan` reads any supported file, checks it (missing, empty, garbage, NaN, faces out of range)
and converts it to mm (declared, given or detected units); `write_mesh` converts from mm and writes
by extension. The formats live one per module, each saying in its docstring why it is facefit's
own code or a library's, with the measured figures (tools/bench_io.py):

    obj.py   OBJ + MTL + texture (numpy)          ply.py   binary PLY (numpy), other PLY (Open3D)
    glb.py   GLB (numpy + json)                   off.py   OFF writer (numpy)
    o3d.py   STL, OFF reading, PCD, XYZ (Open3D)  text.py  the number formatter, units comments
    images.py texture images (OpenCV)
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..config import load_config, section
from ..errors import FacefitError
from ..mesh import Mesh
from ..pipeline.cache import atomic_write_bytes
from .config import IoConfig
from .glb import glb_bytes, glb_units, read_glb
from .o3d import read_o3d_cloud, read_o3d_mesh, write_o3d_cloud, write_o3d_mesh
from .obj import read_obj, write_obj
from .off import write_off
from .ply import read_ply, write_ply
from .text import declared_units
from .units import UNIT_SCALE_MM, check_extent_matches, check_units, detect_units

MESH_FORMATS = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
CLOUD_FORMATS = (".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts")
READ_FORMATS = MESH_FORMATS + CLOUD_FORMATS
WRITE_FORMATS = (".obj", ".ply", ".stl", ".off", ".glb", ".pcd", ".xyz")



# --------------------------------------------------------------------------------------------
# public API


def read_scan(
    path: str | os.PathLike,
    units: str = "auto",
    *,
    check_size: bool = True,
    allow_nonfinite: bool = False,
    texture: bool | str = True,
) -> tuple[Mesh, dict]:
    """Read a scan (mesh or point cloud) and return it in millimetres.

    units: "auto" (the units the file declares, e.g. a facefit-written file, else detected from
    the head's size) or "mm" | "cm" | "m" (checked against the size unless check_size is False).
    allow_nonfinite: keep NaN/inf vertices (for `facefit clean`); otherwise they are an error.
    texture: False leaves the texture image unread (OBJ and PLY; mesh.texture None, uv kept); "defer"
    too, with info["texture_file"] naming the image that attach_texture(mesh, info) decodes.

    Returns (mesh, info) with info = {"units", "scale_to_mm", "units_detected", "units_source"
    ("given" | "file" | "detected"), "format", "path", "n_vertices", "n_faces", "warnings"}, and for an
    OBJ with vt "uv_seam_vertices" and, where vertices have several uv, "corner_uv" ((m, 3, 2) float:
    each face corner's uv, which mesh.uv keeps one of).
    """
    path = Path(path)
    if units != "auto":
        check_units(units, "--units")
    mesh, meta = read_mesh_raw(path, texture=texture)
    finite = np.isfinite(mesh.vertices).all(axis=1)
    if not finite.all() and not allow_nonfinite:
        raise FacefitError(
            f"{path} has {int((~finite).sum())} vertices with NaN or infinite coordinates: "
            f"run `facefit clean {path} --out CLEAN.obj` first"
        )
    if not finite.any():
        raise FacefitError(f"{path} has no finite vertex coordinates: give a scan with geometry in it")
    pts = mesh.vertices if finite.all() else mesh.vertices[finite]  # no 60 MB copy of a 2.5M scan
    cfg = section(load_config(), "io", IoConfig)
    if units == "auto":
        if meta.get("units"):
            units, source = meta["units"], "file"
        else:
            units, source = detect_units(pts), "detected"
    else:
        source = "given"
        if check_size and cfg.check_given_units:
            check_extent_matches(pts, units)
    scale = UNIT_SCALE_MM[units]
    if scale != 1.0:
        mesh = mesh.copy(vertices=mesh.vertices * scale)
    info = {
        "units": units,
        "scale_to_mm": scale,
        "units_detected": source == "detected",
        "units_source": source,
        "format": meta["format"],
        "path": str(path),
        "n_vertices": mesh.n_vertices,
        "n_faces": len(mesh.faces),
        "warnings": meta.get("warnings", []),
    }
    if "uv_seam_vertices" in meta:
        info["uv_seam_vertices"] = meta["uv_seam_vertices"]
    if "corner_uv" in meta:
        info["corner_uv"] = meta["corner_uv"]  # (m, 3, 2) per-corner uv of an OBJ with uv seams
    if "texture_file" in meta:
        info["texture_file"] = meta["texture_file"]
    return mesh, info


def read_mesh(path: str | os.PathLike, units: str = "mm") -> Mesh:
    """Read any mesh / point cloud file whose coordinates are in `units` (no size check): (mesh in mm)."""
    check_units(units)
    mesh, info = read_scan(path, units=units, check_size=False, allow_nonfinite=True)
    return mesh


def write_mesh(path: str | os.PathLike, mesh: Mesh, units: str = "mm") -> list[Path]:
    """Write `mesh` (in mm) to `path` in `units`, atomically, format by extension.

    .obj writes .mtl + .png beside it when the mesh has uv and a texture; .ply is binary with
    vertex colours, per-vertex uv (texture_u/texture_v) and a TextureFile comment; .stl, .off, .glb
    go through Open3D; a mesh without faces is a point cloud (.ply, .pcd, .xyz).
    Returns the paths written.
    """
    path = Path(path)
    check_units(units)
    if not isinstance(mesh, Mesh):
        raise FacefitError(f"write_mesh needs a facefit Mesh, got {type(mesh).__name__}: wrap arrays in Mesh(...)")
    if mesh.n_vertices == 0:
        raise FacefitError(f"refusing to write {path}: the mesh has no vertices")
    ext = path.suffix.lower()
    if ext not in WRITE_FORMATS:
        raise FacefitError(f"cannot write {path}: unknown extension {ext!r}; use one of {', '.join(WRITE_FORMATS)}")
    if len(mesh.faces) and mesh.faces.max() >= mesh.n_vertices:
        raise FacefitError(f"refusing to write {path}: faces index vertex {mesh.faces.max()} of {mesh.n_vertices}")
    scale = 1.0 / UNIT_SCALE_MM[units]
    out = mesh if scale == 1.0 else mesh.copy(vertices=mesh.vertices * scale)
    if ext == ".obj":
        return write_obj(path, out, units)
    if ext == ".ply":
        return write_ply(path, out, units)
    if ext in (".pcd", ".xyz") or (mesh.is_point_cloud and ext != ".obj"):
        if ext not in (".pcd", ".xyz", ".ply"):
            raise FacefitError(f"cannot write a point cloud (no faces) to {ext}: use .ply, .pcd or .xyz")
        return write_o3d_cloud(path, out)
    if ext == ".glb":
        atomic_write_bytes(path, glb_bytes(out, units))
        return [path]
    if ext == ".off":
        return write_off(path, out, units)
    return write_o3d_mesh(path, out)


# --------------------------------------------------------------------------------------------
# reading


def attach_texture(mesh: Mesh, info: dict) -> Mesh:
    """The mesh with the texture image that read_scan(..., texture="defer") left unread decoded
    (info["texture_file"]), or the mesh itself when there is none (`facefit fit` reads the geometry in
    a child process that need not import OpenCV, and decodes the image beside it)."""
    from dataclasses import replace

    from .images import read_image_rgb

    if "texture_file" not in info:
        return mesh
    return replace(mesh, texture=read_image_rgb(Path(info["texture_file"])))


def read_mesh_raw(path: Path, texture: bool | str = True) -> tuple[Mesh, dict]:
    """The file's mesh in its own units, and {"format", "units" (declared or None), "warnings"};
    texture=False: OBJ and PLY texture images are not read ("defer": nor, but named in meta["texture_file"])."""
    path = Path(path)
    if not path.exists():
        raise FacefitError(f"{path} not found: give the path of an existing scan file")
    if path.is_dir():
        raise FacefitError(f"{path} is a folder: give the path of a scan file")
    ext = path.suffix.lower()
    if ext not in READ_FORMATS:
        raise FacefitError(f"{path}: unknown extension {ext!r}; use one of {', '.join(READ_FORMATS)}")
    if path.stat().st_size == 0:
        raise FacefitError(f"{path} is empty: give a file with geometry in it")
    try:
        if ext == ".obj":
            mesh, meta = read_obj(path, texture=texture)
        elif ext == ".ply":
            mesh, meta = read_ply(path, texture=texture)
        elif ext in CLOUD_FORMATS:
            mesh, meta = read_o3d_cloud(path), {}
        elif ext == ".glb" and (got := read_glb(path)) is not None:
            mesh, meta = got
        else:
            mesh, meta = read_o3d_mesh(path), {}
            if ext == ".off":
                meta["units"] = declared_units(path.read_bytes()[:4096])
            if ext == ".glb":
                meta["units"] = glb_units(path)
    except FacefitError:
        raise
    except (ValueError, IndexError, KeyError, UnicodeDecodeError, OverflowError) as exc:
        raise FacefitError(f"{path} is not a readable {ext[1:].upper()} file ({exc}): check or re-export it") from exc
    if mesh.n_vertices == 0:
        raise FacefitError(f"{path} has no vertices: not a readable {ext[1:].upper()} mesh; check or re-export it")
    if len(mesh.faces) and (mesh.faces.min() < 0 or mesh.faces.max() >= mesh.n_vertices):
        raise FacefitError(f"{path} has faces indexing missing vertices: the file is corrupt; re-export it")
    meta.setdefault("format", ext[1:])
    meta.setdefault("warnings", [])
    meta.setdefault("units", None)
    return mesh, meta






































# --------------------------------------------------------------------------------------------
# writing




































