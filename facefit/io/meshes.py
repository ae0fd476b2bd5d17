"""Reading and writing meshes and point clouds: OBJ (+ MTL + texture), PLY, STL, OFF, GLB, PCD, XYZ.

OBJ and binary PLY are read and written with numpy (fast, keep per-vertex uv, colours and the
texture); the other formats go through Open3D. Everything inside the toolkit is in millimetres:
`read_scan` converts to mm, `write_mesh` converts from mm to the units asked for.
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np

from .. import __version__
from ..config import load_config
from ..errors import FacefitError
from ..mesh import Mesh
from .atomic import atomic_path, atomic_write_bytes, atomic_write_text
from .units import UNIT_SCALE_MM, check_extent_matches, check_units, detect_units

MESH_FORMATS = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
CLOUD_FORMATS = (".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts")
READ_FORMATS = MESH_FORMATS + CLOUD_FORMATS
WRITE_FORMATS = (".obj", ".ply", ".stl", ".off", ".glb", ".pcd", ".xyz")

_UNITS_COMMENT = re.compile(rb"^(?:#|comment)\s*(?:facefit\s+)?units[:=\s]\s*(mm|cm|m)\s*$", re.M)


# --------------------------------------------------------------------------------------------
# public API


def read_scan(
    path: str | os.PathLike,
    units: str = "auto",
    *,
    check_size: bool = True,
    allow_nonfinite: bool = False,
) -> tuple[Mesh, dict]:
    """Read a scan (mesh or point cloud) and return it in millimetres.

    units: "auto" (the units the file declares, e.g. a facefit-written file, else detected from
    the head's size) or "mm" | "cm" | "m" (checked against the size unless check_size is False).
    allow_nonfinite: keep NaN/inf vertices (for `facefit clean`); otherwise they are an error.

    Returns (mesh, info) with info = {"units", "scale_to_mm", "units_detected", "units_source"
    ("given" | "file" | "detected"), "format", "path", "n_vertices", "n_faces", "warnings"}.
    """
    path = Path(path)
    if units != "auto":
        check_units(units, "--units")
    mesh, meta = read_mesh_raw(path)
    finite = np.isfinite(mesh.vertices).all(axis=1)
    if not finite.all() and not allow_nonfinite:
        raise FacefitError(
            f"{path} has {int((~finite).sum())} vertices with NaN or infinite coordinates: "
            f"run `facefit clean {path} --out CLEAN.obj` first"
        )
    if not finite.any():
        raise FacefitError(f"{path} has no finite vertex coordinates: give a scan with geometry in it")
    pts = mesh.vertices[finite]
    cfg = load_config().get("io", {})
    if units == "auto":
        if meta.get("units"):
            units, source = meta["units"], "file"
        else:
            units, source = detect_units(pts), "detected"
    else:
        source = "given"
        if check_size and cfg.get("check_given_units", True):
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
        return _write_obj(path, out, units)
    if ext == ".ply":
        return _write_ply(path, out, units)
    if ext in (".pcd", ".xyz") or (mesh.is_point_cloud and ext != ".obj"):
        if ext not in (".pcd", ".xyz", ".ply"):
            raise FacefitError(f"cannot write a point cloud (no faces) to {ext}: use .ply, .pcd or .xyz")
        return _write_o3d_cloud(path, out)
    if ext == ".glb":
        atomic_write_bytes(path, _glb_bytes(out, units))
        return [path]
    if ext == ".off":
        return _write_off(path, out, units)
    return _write_o3d_mesh(path, out)


# --------------------------------------------------------------------------------------------
# reading


def read_mesh_raw(path: Path) -> tuple[Mesh, dict]:
    """The file's mesh in its own units, and {"format", "units" (declared or None), "warnings"}."""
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
            mesh, meta = _read_obj(path)
        elif ext == ".ply":
            mesh, meta = _read_ply(path)
        elif ext in CLOUD_FORMATS:
            mesh, meta = _read_o3d_cloud(path), {}
        elif ext == ".glb" and (got := _read_glb(path)) is not None:
            mesh, meta = got
        else:
            mesh, meta = _read_o3d_mesh(path), {}
            if ext == ".off":
                meta["units"] = _declared_units(path.read_bytes()[:4096])
            if ext == ".glb":
                meta["units"] = _glb_units(path)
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


def _declared_units(head: bytes) -> str | None:
    m = _UNITS_COMMENT.search(head)
    return m.group(1).decode() if m else None


def _line_blocks(data: bytes) -> dict[bytes, list[bytes]]:
    """OBJ lines grouped by keyword ('v', 'vt', 'f', 'mtllib'), as byte chunks of consecutive lines.

    Writers put each kind of line in long runs, so this slices the file into a few big chunks
    instead of handling 700k lines one by one. Each chunk keeps its keywords.
    """
    buf = np.frombuffer(data, np.uint8)
    nl = np.flatnonzero(buf == 10)
    starts = np.concatenate([[0], nl + 1])
    ends = np.concatenate([nl, [len(buf)]])
    keep = starts < len(buf) - 1
    starts, ends = starts[keep], ends[keep]
    c0, c1 = buf[starts], buf[starts + 1]
    blank = (c1 == 32) | (c1 == 9)
    kinds = {
        b"v": (c0 == ord("v")) & blank,
        b"vt": (c0 == ord("v")) & (c1 == ord("t")),
        b"f": (c0 == ord("f")) & blank,
        b"mtllib": (c0 == ord("m")) & (c1 == ord("t")),
    }
    out: dict[bytes, list[bytes]] = {}
    for key, mask in kinds.items():
        idx = np.flatnonzero(mask)
        if len(idx) == 0:
            out[key] = []
            continue
        cut = np.flatnonzero(np.diff(idx) > 1)
        first = np.concatenate([[0], cut + 1])
        last = np.concatenate([cut, [len(idx) - 1]])
        out[key] = [data[starts[idx[a]]:ends[idx[b]]] for a, b in zip(first, last)]
        out[key + b"#"] = [len(idx)]  # number of lines of that kind
    return out


# the letters of each keyword (and a face's '/' separators) to blank out: numbers never hold them
# ('nan' and 'inf' have no v or t, face indices are integers), so one translate pass replaces them all
_BLANKS = {key: bytes.maketrans(letters, b" " * len(letters)) for key, letters in
           ((b"v", b"v"), (b"vt", b"vt"), (b"f", b"f/"))}


def _numbers(chunks: list[bytes], keyword: bytes, dtype) -> np.ndarray | None:
    """All numbers in the chunks' lines after `keyword` ('v', 'vt' or 'f'; and '/' separators), flattened."""
    text = (chunks[0] if len(chunks) == 1 else b" ".join(chunks)).translate(_BLANKS[keyword])
    try:
        return np.fromstring(text, dtype=dtype, sep=" ")
    except ValueError:  # a comment or stray word in the lines: the caller parses line by line
        return None


def _rows(chunks: list[bytes], keyword: bytes, n_lines: int, dtype) -> np.ndarray | None:
    """(n_lines, k) array when every line holds k numbers, else None."""
    vals = _numbers(chunks, keyword, dtype)
    if vals is None or n_lines == 0 or len(vals) % n_lines:
        return None
    return vals.reshape(n_lines, -1)


def _lines(chunks: list[bytes], keyword: bytes) -> list[str]:
    text = b"\n".join(chunks).decode("utf-8", errors="replace")
    n = len(keyword) + 1
    return [s[n:] for s in text.splitlines() if s.strip()]


def _parse_floats_slow(lines: list[str], path: Path) -> np.ndarray:
    """(n, k) floats from lines of numbers (trailing comments, ragged rows: the first k of each)."""
    rows = [s.split("#")[0].split() for s in lines]
    k = min(len(r) for r in rows)
    return np.array([r[:k] for r in rows], dtype=np.float64)


def _obj_index(idx: np.ndarray, n: int) -> np.ndarray:
    """OBJ 1-based (or negative, relative) indices -> 0-based."""
    return np.where(idx > 0, idx - 1, n + idx)


def _parse_obj_faces_slow(f_lines: list[str], n_v: int, n_vt: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Polygons (fan-triangulated) or mixed corner formats, line by line."""
    tris_v, tris_t, has_vt = [], [], True
    for line in f_lines:
        corners = line.split("#")[0].split()
        if len(corners) < 3:
            raise FacefitError(f"OBJ face 'f {line}' has fewer than 3 corners: the file is corrupt")
        split = [c.split("/") for c in corners]
        cv = [int(c[0]) for c in split]
        ct = [int(c[1]) if len(c) > 1 and c[1] else 0 for c in split]
        has_vt = has_vt and all(ct)
        for k in range(1, len(corners) - 1):
            tris_v.append((cv[0], cv[k], cv[k + 1]))
            tris_t.append((ct[0], ct[k], ct[k + 1]))
    fv = _obj_index(np.array(tris_v, np.int64), n_v)
    ft = _obj_index(np.array(tris_t, np.int64), n_vt) if has_vt and n_vt else None
    return fv, ft


def _parse_obj_faces(blocks: dict, n_v: int, n_vt: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(m, 3) vertex indices and (m, 3) texture indices (or None)."""
    chunks = blocks[b"f"]
    if not chunks:
        return np.zeros((0, 3), np.int64), None
    n_lines = blocks[b"f#"][0]
    first = chunks[0].split(b"\n", 1)[0].split()[1].decode(errors="replace")
    parts = first.split("/")
    has_vt = len(parts) > 1 and parts[1] != ""
    per = 1 + has_vt + (len(parts) == 3)  # numbers per corner: v, v/vt, v//vn, v/vt/vn
    arr = _rows(chunks, b"f", n_lines, np.int64)
    if arr is not None and arr.shape[1] == 3 * per:
        arr = arr.reshape(n_lines, 3, per)
        fv = _obj_index(arr[..., 0], n_v)
        ft = _obj_index(arr[..., 1], n_vt) if has_vt else None
        return fv, ft
    return _parse_obj_faces_slow(_lines(chunks, b"f"), n_v, n_vt)


def _read_obj(path: Path) -> tuple[Mesh, dict]:
    data = path.read_bytes()
    units = _declared_units(data[:4096])
    blocks = _line_blocks(data)
    warnings: list[str] = []
    if not blocks[b"v"]:
        raise FacefitError(f"{path} has no 'v' lines: not an OBJ mesh; check or re-export it")
    n_v = blocks[b"v#"][0]
    V = _rows(blocks[b"v"], b"v", n_v, np.float64)
    if V is None:
        V = _parse_floats_slow(_lines(blocks[b"v"], b"v"), path)
    if V.shape[1] < 3:
        raise FacefitError(f"{path}: 'v' lines need 3 coordinates: the file is corrupt")
    vertices = V[:, :3]
    colors = None
    if V.shape[1] >= 6:
        colors = V[:, 3:6]
        if colors.max(initial=0) > 1.0:  # some writers use 0..255
            colors = colors / 255.0
    VT = None
    if blocks[b"vt"]:
        n_vt = blocks[b"vt#"][0]
        VT = _rows(blocks[b"vt"], b"vt", n_vt, np.float64)
        if VT is None:
            VT = _parse_floats_slow(_lines(blocks[b"vt"], b"vt"), path)
        VT = VT[:, :2]
    fv, ft = _parse_obj_faces(blocks, len(vertices), 0 if VT is None else len(VT))
    if len(fv) and (fv.min() < 0 or fv.max() >= len(vertices)):
        raise FacefitError(f"{path} has faces indexing missing vertices: the file is corrupt; re-export it")
    uv = None
    meta: dict = {"format": "obj", "units": units, "warnings": warnings}
    if VT is not None and ft is not None and len(fv):
        if ft.min() < 0 or ft.max() >= len(VT):
            raise FacefitError(f"{path} has faces indexing missing texture coordinates: the file is corrupt")
        uv = np.zeros((len(vertices), 2))
        uv[fv.ravel()] = VT[ft.ravel()]  # one uv per vertex; at seams the last corner wins
        seam = np.abs(uv[fv.ravel()] - VT[ft.ravel()]).max(axis=1) > 1e-9
        meta["uv_seam_vertices"] = int(len(np.unique(fv.ravel()[seam])))
    elif VT is not None and len(VT) == len(vertices):
        uv = VT.copy()  # a textured point set: vt in vertex order
    texture = None
    if uv is not None:
        mtllibs = [s.strip() for s in _lines(blocks[b"mtllib"], b"mtllib")]
        texture = _read_obj_texture(path, mtllibs, warnings)
    return Mesh(vertices, fv, uv=uv, vertex_colors=colors, texture=texture), meta


def _read_obj_texture(path: Path, mtllibs: list[str], warnings: list[str]) -> np.ndarray | None:
    """The first map_Kd image named by the OBJ's material libraries, RGB uint8, or None."""
    for lib in mtllibs:
        mtl = path.parent / lib
        if not mtl.is_file():
            warnings.append(f"material library {lib} not found beside {path.name}: read without texture")
            continue
        for line in mtl.read_text(errors="replace").splitlines():
            line = line.strip()
            if not line.lower().startswith("map_kd"):
                continue
            name = line[6:].strip()
            if name.startswith("-"):  # options such as -s 1 1 1: the file name comes last
                name = name.split()[-1]
            img_path = (mtl.parent / name.replace("\\", "/"))
            if not img_path.is_file():
                warnings.append(f"texture {name} named by {lib} not found: read without texture")
                return None
            return read_image_rgb(img_path)
    return None


def read_image_rgb(path: Path) -> np.ndarray:
    """(h, w, 3) uint8 RGB image (grey, alpha and 16-bit images converted)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FacefitError(f"texture {path} is not a readable image: re-export it as PNG or JPEG")
    if img.dtype == np.uint16:
        img = (img / 257.0 + 0.5).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[..., :3]
    return np.ascontiguousarray(img[..., ::-1])


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _parse_ply_header(data: bytes, path: Path) -> tuple[str, list[dict], int, list[str]]:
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


def _read_ply(path: Path) -> tuple[Mesh, dict]:
    """Binary little-endian PLY with numpy (triangle faces); anything else through Open3D."""
    data = path.read_bytes()
    fmt, elements, body, comments = _parse_ply_header(data, path)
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
            vertices = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
            colors = None
            if all(c in names for c in ("red", "green", "blue")):
                colors = np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.float64)
                if v["red"].dtype.kind in "ui":
                    colors /= float(np.iinfo(v["red"].dtype).max)
            uv = None
            for un, vn in (("texture_u", "texture_v"), ("s", "t"), ("u", "v")):
                if un in names and vn in names:
                    uv = np.stack([v[un], v[vn]], axis=1).astype(np.float64)
                    break
            faces = np.zeros((0, 3), np.int64)
            if "face" in arrays:
                lists = [p for p in next(e for e in elements if e["name"] == "face")["props"] if p[1] == "list"]
                faces = arrays["face"][lists[0][0]].astype(np.int64)
            texture = None
            if uv is not None and texture_file:
                tp = path.parent / texture_file
                if tp.is_file():
                    texture = read_image_rgb(tp)
                else:
                    meta["warnings"].append(f"texture {texture_file} not found beside {path.name}")
            return Mesh(vertices, faces, uv=uv, vertex_colors=colors, texture=texture), meta
    has_faces = any(e["name"] == "face" and e["count"] > 0 for e in elements)
    mesh = _read_o3d_mesh(path) if has_faces else _read_o3d_cloud(path)
    return mesh, meta


def _read_o3d_mesh(path: Path) -> Mesh:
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


def _read_o3d_cloud(path: Path) -> Mesh:
    import open3d as o3d

    fmt = "xyz" if path.suffix.lower() == ".pts" else "auto"
    cloud = o3d.io.read_point_cloud(str(path), format=fmt)
    if len(cloud.points) == 0:
        raise FacefitError(f"{path} has no readable points: check or re-export it")
    return Mesh.from_o3d(cloud)


# --------------------------------------------------------------------------------------------
# writing


# Text rows are built as one uint8 character table with numpy: each number becomes a fixed-width
# block of digit bytes padded with 0 bytes, a row joins prefix, blocks and separators, and dropping
# the 0 bytes leaves '%.Nf' / '%d' text (Python's %-formatting of 100k rows takes ~0.3 s a column set).
_MAX_FAST = 2.0**53  # beyond this a fixed-point integer loses digits: use %-formatting
_LUT3 = np.array([list(f"{i:03d}".encode("ascii")) for i in range(1000)], np.uint8)  # (1000, 3) digit bytes


def _digit_block(x: np.ndarray, decimals: int | None) -> np.ndarray | None:
    """(n, w) uint8 text of x (n,) as '%.{decimals}f' (or '%d' for decimals None), 0-padded on the left.

    Rounds half to even on the binary value times 10**decimals (%-formatting rounds the exact binary
    value: the two can differ by one in the last digit for values within 1e-16 of a tie).
    Returns None for values this cannot write (non-finite, too large): the caller falls back.
    """
    x = np.asarray(x)
    if decimals is None:
        q = np.abs(x.astype(np.int64))
        neg = x < 0
        d = 0
    else:
        d = int(decimals)
        xf = np.asarray(x, np.float64)
        if not np.isfinite(xf).all():
            return None
        scaled = np.abs(xf) * 10.0**d
        if len(scaled) and scaled.max() >= _MAX_FAST:
            return None
        q = np.rint(scaled).astype(np.int64)
        neg = np.signbit(xf)  # as %.Nf: -0.00 for a small negative value
    n = len(q)
    top = int(q.max()) if n else 0
    n_dig = max(len(str(top)), d + 1)  # digits written at most, the integer part's last one always
    # three digits at a time from a lookup table (integer division is the slow part)
    n_chunks = -(-n_dig // 3)
    chunks = np.empty((n, n_chunks), np.int64)
    rest = q
    for j in range(n_chunks - 1, -1, -1):
        rest, chunks[:, j] = np.divmod(rest, 1000)
    digits = np.take(_LUT3, chunks, axis=0).reshape(n, 3 * n_chunks)[:, 3 * n_chunks - n_dig:]
    # leading zeros before the first significant digit (or the units digit) are padding
    n_sig = np.ones(n, np.int64) * (d + 1)
    for k in range(d + 1, n_dig):
        n_sig += q >= 10**k
    digits = digits * (np.arange(n_dig, dtype=np.int64)[None, :] >= (n_dig - n_sig)[:, None])
    # a sign column only when some value needs it (uv and face indices never do)
    parts = [np.where(neg, ord("-"), 0).astype(np.uint8)[:, None]] if neg.any() else []
    parts.append(digits[:, : n_dig - d])
    if d > 0:
        parts += [np.full((n, 1), ord("."), np.uint8), digits[:, n_dig - d:]]
    return np.concatenate(parts, 1)


def _join_blocks(prefix: str, blocks: list[np.ndarray], seps: list[str]) -> bytes:
    """Rows 'prefix b0 sep0 b1 ... \n' from (n, w_i) 0-padded uint8 blocks, with the 0 bytes dropped."""
    n = len(blocks[0])

    def const(text: str) -> np.ndarray:
        return np.broadcast_to(np.frombuffer(text.encode("ascii"), np.uint8), (n, len(text)))

    parts = [const(prefix)] if prefix else []
    for i, b in enumerate(blocks):
        parts.append(b)
        if i < len(seps):
            parts.append(const(seps[i]))
    parts.append(const("\n"))
    table = np.concatenate(parts, 1).ravel()
    return table[table != 0].tobytes()


def _text_table(prefix: str, columns: list[tuple[np.ndarray, int | None]], seps: list[str] | None = None) -> bytes:
    """ASCII rows 'prefix c0 sep0 c1 sep1 ... c(k-1)\n' for k columns of n values each.

    columns: [(values (n,), decimals or None for integers)]; seps: k - 1 separators (default spaces).
    Vectorised: no per-row Python work (falls back to %-formatting for non-finite or huge values).
    """
    n = len(columns[0][0]) if columns else 0
    if n == 0:
        return b""
    seps = seps if seps is not None else [" "] * (len(columns) - 1)
    blocks = [_digit_block(v, d) for v, d in columns]
    if any(b is None for b in blocks):
        row = prefix + "".join(("%d" if d is None else f"%.{d}f") + (seps[i] if i < len(seps) else "")
                               for i, (_, d) in enumerate(columns)) + "\n"
        vals = np.stack([np.asarray(v, np.float64 if d is not None else np.int64) for v, d in columns], 1)
        return ((row * n) % tuple(vals.ravel().tolist())).encode("ascii")
    return _join_blocks(prefix, blocks, seps)


def _format_rows(prefix: str, arr: np.ndarray, fmt: str) -> str:
    """'prefix a b c\n' rows for a (n, k) array with fmt '%d' or '%.Nf' (vectorised, see _text_table)."""
    return _format_rows_bytes(prefix, arr, fmt).decode("ascii")


def _format_rows_bytes(prefix: str, arr: np.ndarray, fmt: str) -> bytes:
    arr = np.asarray(arr)
    n, k = arr.shape
    if n == 0:
        return b""
    m = re.fullmatch(r"%\.(\d+)f", fmt)
    if fmt != "%d" and m is None:
        row = prefix + " ".join([fmt] * k) + "\n"
        return ((row * n) % tuple(arr.ravel().tolist())).encode("ascii")
    d = None if fmt == "%d" else int(m.group(1))
    return _text_table(prefix, [(arr[:, j], d) for j in range(k)])


def _decimals(units: str, io_cfg: dict | None = None) -> int:
    io_cfg = load_config().get("io", {}) if io_cfg is None else io_cfg
    d = int(io_cfg.get("coordinate_decimals_mm", 6))
    return d + int(round(math.log10(UNIT_SCALE_MM[units])))


def _encode_png(image: np.ndarray) -> bytes:
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise FacefitError(f"texture must be (h, w, 3) uint8 RGB, got {img.dtype} {img.shape}: convert it first")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))
    if not ok:
        raise FacefitError("could not encode the texture as PNG")
    return buf.tobytes()


def _write_obj(path: Path, mesh: Mesh, units: str, decimals: int | None = None) -> list[Path]:
    cfg = load_config().get("io", {})
    cd = _decimals(units, cfg) if decimals is None else int(decimals)
    uvd = int(cfg.get("uv_decimals", 7))
    cold = int(cfg.get("color_decimals", 4))
    written = []
    parts = [f"# facefit {__version__}\n# units: {units}\n".encode("ascii")]
    textured = mesh.uv is not None and mesh.texture is not None and not mesh.is_point_cloud
    if textured:
        mtl_path, png_path = path.with_suffix(".mtl"), path.with_suffix(".png")
        atomic_write_bytes(png_path, _encode_png(mesh.texture))
        atomic_write_text(
            mtl_path,
            f"# facefit {__version__}\nnewmtl material0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\n"
            f"map_Kd {png_path.name}\n",
        )
        written += [png_path, mtl_path]
        parts.append(f"mtllib {mtl_path.name}\n".encode("ascii"))
    if mesh.vertex_colors is not None:
        v, c = mesh.vertices, mesh.vertex_colors
        parts.append(_text_table("v ", [(v[:, j], cd) for j in range(3)] + [(c[:, j], cold) for j in range(3)]))
    else:
        parts.append(_format_rows_bytes("v ", mesh.vertices, f"%.{cd}f"))
    if mesh.uv is not None:
        parts.append(_format_rows_bytes("vt ", mesh.uv, f"%.{uvd}f"))
    if len(mesh.faces):
        if textured:
            parts.append(b"usemtl material0\n")
        f1 = mesh.faces + 1
        if mesh.uv is not None:
            parts.append(_format_rows_pairs(f1))
        else:
            parts.append(_format_rows_bytes("f ", f1, "%d"))
    atomic_write_bytes(path, b"".join(parts))
    return [path] + written


def _write_off(path: Path, mesh: Mesh, units: str) -> list[Path]:
    """ASCII OFF at full precision (Open3D writes 6 significant digits); colours as COFF."""
    cd = _decimals(units)
    if mesh.vertex_colors is not None:
        head = "COFF"
        c = np.clip(np.rint(mesh.vertex_colors * 255.0), 0, 255)
        rows = np.hstack([mesh.vertices, c, np.full((len(c), 1), 255.0)])
        row = " ".join([f"%.{cd}f"] * 3 + ["%d"] * 4) + "\n"
        body = (row * len(rows)) % tuple(rows.ravel().tolist())
    else:
        head = "OFF"
        body = _format_rows("", mesh.vertices, f"%.{cd}f")
    text = f"{head}\n# facefit {__version__}\n# units: {units}\n{mesh.n_vertices} {len(mesh.faces)} 0\n"
    atomic_write_text(path, text + body + _format_rows("3 ", mesh.faces, "%d"))
    return [path]


def _format_rows_pairs(f1: np.ndarray) -> bytes:
    """'f a/a b/b c/c' rows: vertex and texture indices are the same (one uv per vertex)."""
    if len(f1) == 0:
        return b""
    blocks = [_digit_block(f1[:, j], None) for j in range(3)]  # each index written twice, formatted once
    return _join_blocks("f ", [blocks[j // 2] for j in range(6)], ["/", " ", "/", " ", "/"])


def _write_ply(path: Path, mesh: Mesh, units: str) -> list[Path]:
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
        atomic_write_bytes(png, _encode_png(mesh.texture))
        written.append(png)
        comments.append(f"comment TextureFile {png.name}")
    header = ["ply", "format binary_little_endian 1.0", *comments, f"element vertex {mesh.n_vertices}", *props]
    body = [v.tobytes()]
    if len(mesh.faces):
        header += [f"element face {len(mesh.faces)}", "property list uchar int vertex_indices"]
        f = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        f["n"] = 3
        f["i"] = mesh.faces
        body.append(f.tobytes())
    header.append("end_header")
    atomic_write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + b"".join(body))
    return [path] + written


def _glb_bytes(mesh: Mesh, units: str) -> bytes:
    """A glTF 2.0 binary: float32 positions, uint32 indices, COLOR_0, TEXCOORD_0 and the embedded PNG.

    (Open3D 0.20 writes GLB files its own reader rejects, so facefit writes them itself.)
    """
    import json
    import struct

    blobs, views, accessors = [], [], []

    def add_view(data: bytes, target: int | None = None) -> int:
        offset = sum(len(b) for b in blobs)
        blobs.append(data + b"\0" * (-len(data) % 4))
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(data)}
        if target:
            view["target"] = target
        views.append(view)
        return len(views) - 1

    def add_accessor(arr: np.ndarray, ctype: int, kind: str, target: int, bounds: bool = False) -> int:
        acc = {"bufferView": add_view(arr.tobytes(), target), "componentType": ctype, "count": len(arr), "type": kind}
        if bounds:
            acc["min"], acc["max"] = arr.min(0).tolist(), arr.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    attrs = {"POSITION": add_accessor(mesh.vertices.astype("<f4"), 5126, "VEC3", 34962, bounds=True)}
    if mesh.vertex_colors is not None:
        attrs["COLOR_0"] = add_accessor(np.clip(mesh.vertex_colors, 0, 1).astype("<f4"), 5126, "VEC3", 34962)
    if mesh.uv is not None:
        tc = np.column_stack([mesh.uv[:, 0], 1.0 - mesh.uv[:, 1]]).astype("<f4")  # glTF: v down
        attrs["TEXCOORD_0"] = add_accessor(tc, 5126, "VEC2", 34962)
    prim = {"attributes": attrs, "mode": 4 if len(mesh.faces) else 0}
    if len(mesh.faces):
        prim["indices"] = add_accessor(mesh.faces.astype("<u4").ravel(), 5125, "SCALAR", 34963)
    doc = {
        "asset": {"version": "2.0", "generator": f"facefit {__version__}", "extras": {"units": units}},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}], "meshes": [{"primitives": [prim]}],
        "accessors": accessors, "bufferViews": views,
    }
    if mesh.uv is not None and mesh.texture is not None and len(mesh.faces):
        img_view = add_view(_encode_png(mesh.texture))
        doc["images"] = [{"bufferView": img_view, "mimeType": "image/png"}]
        doc["samplers"] = [{"magFilter": 9729, "minFilter": 9729}]
        doc["textures"] = [{"source": 0, "sampler": 0}]
        doc["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0}}]
        prim["material"] = 0
    binary = b"".join(blobs)
    doc["buffers"] = [{"byteLength": len(binary)}]
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
            + struct.pack("<II", len(binary), 0x004E4942) + binary)


_GLTF_DTYPES = {5120: "i1", 5121: "u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_GLTF_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _read_glb(path: Path) -> tuple[Mesh, dict] | None:
    """A GLB of untransformed triangle primitives (what facefit writes) with numpy; None when the
    file uses what this reader does not (node transforms, strides, sparse accessors): Open3D reads it."""
    import json
    import struct

    data = path.read_bytes()
    if len(data) < 20 or data[:4] != b"glTF":
        raise FacefitError(f"{path} is not a GLB file (no glTF header): check or re-export it")
    n_js = struct.unpack("<I", data[12:16])[0]
    doc = json.loads(data[20:20 + n_js])
    bin_start = 20 + n_js + 8
    binary = data[bin_start:]
    if any(k in node for node in doc.get("nodes", []) for k in ("matrix", "translation", "rotation", "scale")):
        return None

    def accessor(i: int) -> np.ndarray:
        acc = doc["accessors"][i]
        view = doc["bufferViews"][acc["bufferView"]]
        if "sparse" in acc or view.get("byteStride") or view.get("buffer", 0) != 0:
            raise LookupError
        width = _GLTF_WIDTH[acc["type"]]
        dt = np.dtype(_GLTF_DTYPES[acc["componentType"]])
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        arr = np.frombuffer(binary, dtype=dt, count=acc["count"] * width, offset=start).reshape(-1, width)
        if acc.get("normalized") and dt.kind == "u":
            arr = arr / float(np.iinfo(dt).max)
        return arr

    try:
        parts = []
        for m in doc.get("meshes", []):
            for prim in m["primitives"]:
                if prim.get("mode", 4) != 4:
                    return None
                a = prim["attributes"]
                v = accessor(a["POSITION"]).astype(np.float64)
                f = accessor(prim["indices"]).reshape(-1, 3).astype(np.int64) if "indices" in prim else np.arange(len(v)).reshape(-1, 3)
                col = accessor(a["COLOR_0"])[:, :3].astype(np.float64) if "COLOR_0" in a else None
                uv = accessor(a["TEXCOORD_0"]).astype(np.float64) if "TEXCOORD_0" in a else None
                if uv is not None:
                    uv = np.column_stack([uv[:, 0], 1.0 - uv[:, 1]])
                parts.append((v, f, col, uv, prim.get("material")))
    except (LookupError, KeyError):
        return None
    if not parts:
        raise FacefitError(f"{path} has no meshes: check or re-export it")
    offsets = np.cumsum([0] + [len(p[0]) for p in parts])
    V = np.concatenate([p[0] for p in parts])
    F = np.concatenate([p[1] + o for p, o in zip(parts, offsets)])
    col = np.concatenate([p[2] for p in parts]) if all(p[2] is not None for p in parts) else None
    uv = np.concatenate([p[3] for p in parts]) if all(p[3] is not None for p in parts) else None
    texture = None
    mat = parts[0][4]
    if uv is not None and mat is not None:
        try:
            tex_i = doc["materials"][mat]["pbrMetallicRoughness"]["baseColorTexture"]["index"]
            img = doc["images"][doc["textures"][tex_i]["source"]]
            view = doc["bufferViews"][img["bufferView"]]
            import cv2

            raw = np.frombuffer(binary, np.uint8, count=view["byteLength"], offset=view.get("byteOffset", 0))
            bgr = cv2.imdecode(raw, cv2.IMREAD_COLOR)
            texture = None if bgr is None else np.ascontiguousarray(bgr[..., ::-1])
        except (KeyError, IndexError):
            texture = None
    units = doc.get("asset", {}).get("extras", {}).get("units")
    meta = {"format": "glb", "units": units if units in UNIT_SCALE_MM else None, "warnings": []}
    return Mesh(V, F, uv=uv, vertex_colors=col, texture=texture), meta


def _glb_units(path: Path) -> str | None:
    """The units a facefit-written GLB declares in asset.extras, or None."""
    import json
    import struct

    with open(path, "rb") as fh:
        head = fh.read(20)
        if len(head) < 20 or head[:4] != b"glTF":
            return None
        n = struct.unpack("<I", head[12:16])[0]
        try:
            doc = json.loads(fh.read(n))
        except ValueError:
            return None
    units = doc.get("asset", {}).get("extras", {}).get("units")
    return units if units in UNIT_SCALE_MM else None


def _write_o3d_mesh(path: Path, mesh: Mesh) -> list[Path]:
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


def _write_o3d_cloud(path: Path, mesh: Mesh) -> list[Path]:
    import open3d as o3d

    cloud = Mesh(mesh.vertices, vertex_colors=mesh.vertex_colors).to_o3d()
    with atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(tmp, cloud, write_ascii=path.suffix.lower() == ".xyz", print_progress=False):
            raise FacefitError(f"Open3D could not write {path}: check the folder is writable")
    return [path]
