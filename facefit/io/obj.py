"""Wavefront OBJ (+ MTL + texture image): read and write with numpy.

Own code, because no library does the job as fast: it keeps one uv per vertex (a vertex is split
only on a real uv seam), the texture, vertex colours and the `# units:` comment. A 158k-vertex
simulated scan (21.8 MB, `python tools/bench_io.py DB`, 2 busy cores): read 0.28 s (Open3D 0.55 s,
uv per triangle corner only; trimesh 0.81 s, no texture without Pillow; meshio 1.35 s, no texture);
write 0.40 s (Open3D 0.58 s without uv; trimesh 0.59 s; meshio 0.95 s).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import __version__
from ..config import load_config, section
from ..errors import FacefitError
from ..mesh import Mesh
from ..pipeline.cache import atomic_write_bytes, atomic_write_text
from .config import IoConfig
from .images import encode_png, read_image_rgb
from .text import coordinate_decimals, declared_units, format_rows_bytes, format_rows_pairs, text_table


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


def vertex_uv(n_vertices: int, fv: np.ndarray, vt: np.ndarray, ft: np.ndarray) -> tuple[np.ndarray, int]:
    """(uv (n_vertices, 2) float: one texture coordinate per vertex, 0 where no face uses the vertex;
    the number of seam vertices, whose corners disagree) from faces fv (m, 3) into the vertices and
    ft (m, 3) into vt (k, 2). At a seam the last corner wins."""
    if len(vt) == n_vertices and np.array_equal(fv, ft):
        # vt in vertex order (facefit's own files): no seam, no per-corner gather (0.09 s at 158k)
        uv = np.zeros((n_vertices, 2))
        used = np.bincount(fv.ravel(), minlength=n_vertices) > 0
        uv[used] = vt[used]
        return uv, 0
    uv = np.zeros((n_vertices, 2))
    uv[fv.ravel()] = vt[ft.ravel()]
    seam = np.abs(uv[fv.ravel()] - vt[ft.ravel()]).max(axis=1) > 1e-9
    return uv, int(len(np.unique(fv.ravel()[seam])))


def read_obj(path: Path, texture: bool | str = True) -> tuple[Mesh, dict]:
    """texture=False: the texture image is not decoded (a fit needs the uv only: james' 2400 x 1600 JPEG
    and OpenCV's import cost 0.1-0.2 s of a command); "defer": not decoded either, its file named in
    meta["texture_file"] (io.attach_texture decodes it later, in another process)."""
    data = path.read_bytes()
    units = declared_units(data[:4096])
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
        uv, meta["uv_seam_vertices"] = vertex_uv(len(vertices), fv, VT, ft)
    elif VT is not None and len(VT) == len(vertices):
        uv = VT.copy()  # a textured point set: vt in vertex order
    if meta.get("uv_seam_vertices"):
        # each face corner's uv (m, 3, 2), for the texture step: the per-vertex uv keeps one at a seam
        meta["corner_uv"] = VT[ft]
    image = None
    if uv is not None and texture:
        mtllibs = [s.strip() for s in _lines(blocks[b"mtllib"], b"mtllib")]
        image_file = obj_texture_file(path, mtllibs, warnings)
        if image_file is not None and texture == "defer":
            meta["texture_file"] = str(image_file)
        elif image_file is not None:
            image = read_image_rgb(image_file)
    return Mesh(vertices, fv, uv=uv, vertex_colors=colors, texture=image), meta


def read_obj_texture(path: Path, mtllibs: list[str], warnings: list[str]) -> np.ndarray | None:
    """The first map_Kd image named by the OBJ's material libraries, RGB uint8, or None."""
    image_file = obj_texture_file(path, mtllibs, warnings)
    return None if image_file is None else read_image_rgb(image_file)


def obj_texture_file(path: Path, mtllibs: list[str], warnings: list[str]) -> Path | None:
    """The first map_Kd image file named by the OBJ's material libraries, or None."""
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
            return img_path
    return None


def write_obj(path: Path, mesh: Mesh, units: str, decimals: int | None = None) -> list[Path]:
    cfg = section(load_config(), "io", IoConfig)
    cd = coordinate_decimals(units, cfg.coordinate_decimals_mm) if decimals is None else int(decimals)
    uvd, cold = cfg.uv_decimals, cfg.color_decimals
    written = []
    parts = [f"# facefit {__version__}\n# units: {units}\n".encode("ascii")]
    textured = mesh.uv is not None and mesh.texture is not None and not mesh.is_point_cloud
    if textured:
        mtl_path, png_path = path.with_suffix(".mtl"), path.with_suffix(".png")
        atomic_write_bytes(png_path, encode_png(mesh.texture))
        atomic_write_text(
            mtl_path,
            f"# facefit {__version__}\nnewmtl material0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\n"
            f"map_Kd {png_path.name}\n",
        )
        written += [png_path, mtl_path]
        parts.append(f"mtllib {mtl_path.name}\n".encode("ascii"))
    if mesh.vertex_colors is not None:
        v, c = mesh.vertices, mesh.vertex_colors
        parts.append(text_table("v ", [(v[:, j], cd) for j in range(3)] + [(c[:, j], cold) for j in range(3)]))
    else:
        parts.append(format_rows_bytes("v ", mesh.vertices, f"%.{cd}f"))
    if mesh.uv is not None:
        parts.append(format_rows_bytes("vt ", mesh.uv, f"%.{uvd}f"))
    if len(mesh.faces):
        if textured:
            parts.append(b"usemtl material0\n")
        f1 = mesh.faces + 1
        if mesh.uv is not None:
            parts.append(format_rows_pairs(f1))
        else:
            parts.append(format_rows_bytes("f ", f1, "%d"))
    atomic_write_bytes(path, b"".join(parts))
    return [path] + written
