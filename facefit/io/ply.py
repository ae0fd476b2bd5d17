"""PLY: binary little-endian read and write with numpy (vertex colours, per-vertex uv as
texture_u/texture_v, `comment units mm`, `comment TextureFile x.png`); ASCII and other PLY variants
are read with Open3D.

Own code for the binary case: the libraries drop what facefit needs or are slower. The 158k-vertex
scan as binary PLY (9.1 MB, `python tools/bench_io.py DB`): read 0.022 s (Open3D 0.079 s and no uv;
meshio 0.21 s; trimesh needs Pillow for it); write 0.023 s with fsync (meshio 0.006 s and trimesh
0.011 s, but neither writes the units or TextureFile comments; Open3D 0.026 s without uv).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import FacefitError
from ..mesh import Mesh
from ..pipeline.cache import atomic_path, atomic_write_bytes
from .images import encode_png, read_image_rgb
from .o3d import read_o3d_cloud, read_o3d_mesh

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def parse_ply_header(data: bytes, path: Path) -> tuple[str, list[dict], int, list[str]]:
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise FacefitError(f"{path} is not a PLY file (no 'ply' ... 'end_header' header): check or re-export it")
    nl = data.find(b"\n", end)
    header = data[:nl].decode("ascii", errors="replace").splitlines()
    fmt, elements, comments = "", [], []
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] in ("comment", "obj_info"):
            comments.append(" ".join(tok[1:]))
        elif tok[0] == "element":
            elements.append({"name": tok[1], "count": int(tok[2]), "props": []})
        elif tok[0] == "property":
            if tok[1] == "list":
                elements[-1]["props"].append((tok[4], "list", tok[2], tok[3]))
            else:
                elements[-1]["props"].append((tok[2], tok[1]))
    return fmt, elements, nl + 1, comments


def _fields(records: np.ndarray, names: tuple[str, ...], dtype) -> np.ndarray:
    """(n, k) array of the named fields of structured records: a strided view of same-typed, evenly
    spaced fields (x, y, z of a vertex record) copied once, instead of one gather per field and a
    stack (2.5M vertices: 0.05 s instead of 0.3 s)."""
    from numpy.lib import recfunctions

    return np.ascontiguousarray(recfunctions.structured_to_unstructured(records[list(names)]), dtype=dtype)


def read_ply(path: Path, texture: bool | str = True) -> tuple[Mesh, dict]:
    """Binary little-endian PLY with numpy (triangle faces); anything else through Open3D.
    texture=False: the TextureFile image is not read; "defer": nor, but named in meta["texture_file"]."""
    data = path.read_bytes()
    fmt, elements, body, comments = parse_ply_header(data, path)
    units = None
    texture_file = None
    for c in comments:
        m = re.match(r"^(?:facefit\s+)?units[:=\s]\s*(mm|cm|m)$", c.strip())
        if m:
            units = m.group(1)
        if c.startswith("TextureFile "):
            texture_file = c[len("TextureFile "):].strip()
    meta = {"format": "ply", "units": units, "warnings": []}
    fast = fmt == "binary_little_endian" and [e["name"] for e in elements][:1] == ["vertex"]
    fast = fast and all(e["name"] in ("vertex", "face") for e in elements)
    if fast:
        offset = body
        arrays = {}
        for e in elements:
            fields = []
            for p in e["props"]:
                if p[1] == "list":
                    fields.append((p[0] + "_n", _PLY_TYPES[p[2]]))
                    fields.append((p[0], _PLY_TYPES[p[3]], (3,)))
                else:
                    fields.append((p[0], _PLY_TYPES[p[1]]))
            dt = np.dtype(fields).newbyteorder("<")
            need = dt.itemsize * e["count"]
            if offset + need > len(data):
                raise FacefitError(f"{path} is truncated ({e['name']} data ends early): re-export it")
            arr = np.frombuffer(data, dtype=dt, count=e["count"], offset=offset)
            offset += need
            arrays[e["name"]] = arr
        faces_ok = True
        if "face" in arrays:
            lists = [p for p in next(e for e in elements if e["name"] == "face")["props"] if p[1] == "list"]
            faces_ok = len(lists) == 1 and (arrays["face"][lists[0][0] + "_n"] == 3).all()
        if faces_ok and offset == len(data):
            v = arrays["vertex"]
            names = v.dtype.names
            vertices = _fields(v, ("x", "y", "z"), np.float64)
            colors = None
            if all(c in names for c in ("red", "green", "blue")):
                colors = np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.float64)
                if v["red"].dtype.kind in "ui":
                    colors /= float(np.iinfo(v["red"].dtype).max)
            uv = None
            for un, vn in (("texture_u", "texture_v"), ("s", "t"), ("u", "v")):
                if un in names and vn in names:
                    uv = _fields(v, (un, vn), np.float64)
                    break
            faces = np.zeros((0, 3), np.int64)
            if "face" in arrays:
                lists = [p for p in next(e for e in elements if e["name"] == "face")["props"] if p[1] == "list"]
                faces = np.ascontiguousarray(arrays["face"][lists[0][0]]).astype(np.int64)
            image = None
            if uv is not None and texture_file and texture:
                tp = path.parent / texture_file
                if tp.is_file() and texture == "defer":
                    meta["texture_file"] = str(tp)
                elif tp.is_file():
                    image = read_image_rgb(tp)
                else:
                    meta["warnings"].append(f"texture {texture_file} not found beside {path.name}")
            return Mesh(vertices, faces, uv=uv, vertex_colors=colors, texture=image), meta
    has_faces = any(e["name"] == "face" and e["count"] > 0 for e in elements)
    mesh = read_o3d_mesh(path) if has_faces else read_o3d_cloud(path)
    return mesh, meta


def write_ply(path: Path, mesh: Mesh, units: str) -> list[Path]:
    written = []
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    props = ["property double x", "property double y", "property double z"]
    if mesh.vertex_colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        props += ["property uchar red", "property uchar green", "property uchar blue"]
    if mesh.uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
        props += ["property float texture_u", "property float texture_v"]
    v = np.empty(mesh.n_vertices, dtype=fields)
    v["x"], v["y"], v["z"] = mesh.vertices.T
    if mesh.vertex_colors is not None:
        c = np.clip(np.rint(mesh.vertex_colors * 255.0), 0, 255).astype(np.uint8)
        v["red"], v["green"], v["blue"] = c.T
    if mesh.uv is not None:
        v["texture_u"], v["texture_v"] = mesh.uv.T
    comments = [f"comment facefit {__version__}", f"comment units {units}"]
    if mesh.uv is not None and mesh.texture is not None:
        png = path.with_suffix(".png")
        atomic_write_bytes(png, encode_png(mesh.texture))
        written.append(png)
        comments.append(f"comment TextureFile {png.name}")
    header = ["ply", "format binary_little_endian 1.0", *comments, f"element vertex {mesh.n_vertices}", *props]
    body = [v]
    if len(mesh.faces):
        header += [f"element face {len(mesh.faces)}", "property list uchar int vertex_indices"]
        f = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        f["n"] = 3
        f["i"] = mesh.faces
        body.append(f)
    header.append("end_header")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        # the arrays go to the file as they are: joining them into one bytes object first cost a copy
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        for part in body:
            fh.write(memoryview(part))
        fh.flush()
        os.fsync(fh.fileno())
    return [path] + written
