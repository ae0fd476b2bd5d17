"""The textured head's files: head.obj + head.mtl + head_texture.png (+ ear_l.png, ear_r.png, eye_l.png,
eye_r.png: the ears and eyes as their own materials), head.glb (one file, the images embedded) and head_colours.ply (vertex colours).

Texture coordinates are per face corner (the cylinder's seam and the ears need their own), so the
OBJ writes one `vt` per distinct (u, v) and the GLB one vertex per distinct (vertex, uv) pair in
each material's primitive. The skin texture's u runs past 1 on the faces that cross the seam at the
back of the head: both formats' default texture wrap (repeat) maps it back onto the image.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import FacefitError
from ..io.images import encode_png

SKIN = "skin"
TEXTURE_FILE = "head_texture.png"


@dataclass(frozen=True)
class Material:
    """One material of a textured head: name, image (h, w, 3) uint8, faces (k,) int into the head's
    faces, face_uv (k, 3, 2) float (v up), and the image's file name."""

    name: str
    image: np.ndarray
    faces: np.ndarray
    face_uv: np.ndarray
    file: str


def head_materials(n_faces: int, face_uv: np.ndarray, image: np.ndarray, ears: list | None = None) -> list[Material]:
    """The head's materials: the skin (every face the parts do not take, the cylindrical face_uv
    (m, 3, 2) and image) and one per part with a texture of its own (ears.EarTexture, eyes.EyeTexture:
    side, faces, face_uv, image; named by its `material`, else ear_<side>)."""
    taken = np.zeros(n_faces, bool)
    mats = []
    for ear in ears or []:
        f = np.asarray(ear.faces, np.int64)
        if len(f) == 0:
            continue
        if f.min() < 0 or f.max() >= n_faces or len(f) != len(ear.face_uv):
            raise FacefitError(f"ear texture '{ear.side}' names faces outside the head or has no uv for each: "
                               "check the ear step")
        taken[f] = True
        name = getattr(ear, "material", None) or f"ear_{ear.side}"
        mats.append(Material(name, np.asarray(ear.image, np.uint8), f, np.asarray(ear.face_uv, np.float64), f"{name}.png"))
    skin = np.flatnonzero(~taken)
    return [Material(SKIN, np.asarray(image, np.uint8), skin, np.asarray(face_uv, np.float64)[skin], TEXTURE_FILE)] + mats


def _unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unique rows, inverse) of a (k, d) float array, rows equal to 1e-9 counted as one."""
    key = np.round(a, 9)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    return uniq, inv.ravel()


def obj_text(vertices: np.ndarray, faces: np.ndarray, materials: list[Material], mtl_name: str, units: str) -> str:
    """The OBJ text: v (vertices (n, 3) in the file's units), vt per distinct corner uv, the faces in
    the head's own order (a `usemtl` wherever the material changes), so face i of the file is face i
    of the generic head."""
    lines = [f"# facefit {__version__}", f"# units: {units}", f"mtllib {mtl_name}"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    all_uv = np.concatenate([m.face_uv.reshape(-1, 2) for m in materials])
    uniq, inv = _unique_rows(all_uv)
    lines += [f"vt {u:.7f} {v:.7f}" for u, v in uniq]
    face_mat = np.full(len(faces), -1, np.int64)
    face_vt = np.zeros((len(faces), 3), np.int64)
    start = 0
    for k, m in enumerate(materials):
        face_mat[m.faces] = k
        face_vt[m.faces] = inv[start:start + 3 * len(m.faces)].reshape(-1, 3) + 1
        start += 3 * len(m.faces)
    fv = faces + 1
    current = -1
    for i in np.flatnonzero(face_mat >= 0).tolist():
        if face_mat[i] != current:
            current = int(face_mat[i])
            lines.append(f"usemtl {materials[current].name}")
        (a, b, c), (ta, tb, tc) = fv[i], face_vt[i]
        lines.append(f"f {a}/{ta} {b}/{tb} {c}/{tc}")
    return "\n".join(lines) + "\n"


def mtl_text(materials: list[Material]) -> str:
    out = [f"# facefit {__version__}"]
    for m in materials:
        out += [f"newmtl {m.name}", "Ka 1 1 1", "Kd 1 1 1", "Ks 0 0 0", "illum 1", f"map_Kd {m.file}", ""]
    return "\n".join(out)


def glb_bytes(vertices: np.ndarray, faces: np.ndarray, materials: list[Material], units: str) -> bytes:
    """A glTF 2.0 binary: one mesh, a primitive per material (its own vertices: one per distinct
    (vertex, uv) pair), every image embedded as PNG, samplers repeating (the skin's seam)."""
    from ..io.glb import GlbBuffer

    buf = GlbBuffer()
    add_view, add_accessor = buf.add_view, buf.add_accessor

    prims, images, textures, mats = [], [], [], []
    for i, m in enumerate(materials):
        corner_v = faces[m.faces].reshape(-1)
        corner_uv = m.face_uv.reshape(-1, 2)
        key = np.column_stack([corner_v.astype(np.float64), corner_uv])
        uniq, inv = _unique_rows(key)
        pos = vertices[uniq[:, 0].astype(np.int64)].astype("<f4")
        tc = np.column_stack([uniq[:, 1], 1.0 - uniq[:, 2]]).astype("<f4")  # glTF: v down
        attrs = {"POSITION": add_accessor(pos, 5126, "VEC3", 34962, bounds=True),
                 "TEXCOORD_0": add_accessor(tc, 5126, "VEC2", 34962)}
        idx = add_accessor(inv.astype("<u4"), 5125, "SCALAR", 34963)
        prims.append({"attributes": attrs, "indices": idx, "material": i, "mode": 4})
        images.append({"bufferView": add_view(encode_png(m.image)), "mimeType": "image/png", "name": m.file})
        textures.append({"source": i, "sampler": 0})
        mats.append({"name": m.name, "pbrMetallicRoughness": {"baseColorTexture": {"index": i}, "metallicFactor": 0.0,
                                                              "roughnessFactor": 0.8}})
    doc = {
        "asset": {"version": "2.0", "generator": f"facefit {__version__}", "extras": {"units": units}},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": "head"}],
        "meshes": [{"name": "head", "primitives": prims}],
        "images": images, "textures": textures, "materials": mats,
        "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 33071}],
    }
    return buf.pack(doc)


def vertex_colours_from_materials(n_vertices: int, faces: np.ndarray, materials: list[Material]) -> np.ndarray:
    """(n, 3) float in [0, 1]: each vertex's colour, the mean of its face corners' texture samples
    (every material's image at the corners' uv; a vertex on no face stays grey)."""
    from .binding import sample_image

    acc = np.zeros((n_vertices, 3))
    cnt = np.zeros(n_vertices)
    for m in materials:
        uv = m.face_uv.reshape(-1, 2)
        col = sample_image(m.image, uv)
        v = faces[m.faces].reshape(-1)
        np.add.at(acc, v, col)
        np.add.at(cnt, v, 1.0)
    out = np.full((n_vertices, 3), 0.5)
    ok = cnt > 0
    out[ok] = acc[ok] / cnt[ok, None]
    return out


def write_textured_head(out_dir: str | Path, vertices: np.ndarray, faces: np.ndarray, materials: list[Material],
                        units: str = "mm") -> list[Path]:
    """Write head.obj, head.mtl, the materials' PNGs, head.glb and head_colours.ply into out_dir
    (vertices (n, 3) in mm, written in `units`; each file atomically). Returns the paths written."""
    from ..io import write_mesh
    from ..io.units import UNIT_SCALE_MM
    from ..mesh import Mesh
    from ..pipeline.cache import atomic_write_bytes, atomic_write_text

    if units not in UNIT_SCALE_MM:
        raise FacefitError(f"unknown units '{units}': expected one of {', '.join(UNIT_SCALE_MM)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    V = np.asarray(vertices, np.float64) / UNIT_SCALE_MM[units]
    faces = np.asarray(faces, np.int64)
    written = []
    for m in materials:
        written.append(atomic_write_bytes(out / m.file, encode_png(m.image)))
    written.append(atomic_write_text(out / "head.mtl", mtl_text(materials)))
    written.append(atomic_write_text(out / "head.obj", obj_text(V, faces, materials, "head.mtl", units)))
    written.append(atomic_write_bytes(out / "head.glb", glb_bytes(V, faces, materials, units)))
    colours = vertex_colours_from_materials(len(V), faces, materials)
    written += write_mesh(out / "head_colours.ply", Mesh(np.asarray(vertices, np.float64), faces, vertex_colors=colours),
                          units=units)
    return written


# --------------------------------------------------------------------------------------------
# reading back (tests, morphing)


@dataclass(frozen=True)
class TexturedHead:
    """A textured head read back: vertices (n, 3) in the file's units, faces (m, 3) int, face_uv
    (m, 3, 2) float (v up) or None when some face corner has no vt, face_material (m,) int into
    materials (names, in the material library's order, then any it does not declare; "" for faces
    before any usemtl), images {name: (h, w, 3) uint8} of the materials whose map_Kd image exists,
    units (the file's `# units:` comment) or None."""

    vertices: np.ndarray
    faces: np.ndarray
    face_uv: np.ndarray | None
    face_material: np.ndarray
    materials: list[str]
    images: dict
    units: str | None


def read_textured_obj(path: str | Path) -> TexturedHead:
    """Read an OBJ with per-corner uv and materials (usemtl groups, mtllib map_Kd images): a head.obj
    written by write_textured_head, a morph frame, or any such file (polygons are fanned into
    triangles; negative, relative indices are taken)."""
    from ..io.images import read_image_rgb

    path = Path(path)
    if not path.is_file():
        raise FacefitError(f"{path} not found: give a head.obj written by facefit texture or process")
    V, VT, F, FT, FM = [], [], [], [], []
    mat_names: list[str] = []
    current = -1
    libs: list[str] = []
    units = None
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                V.append(line.split()[1:4])
            elif line.startswith("vt "):
                VT.append(line.split()[1:3])
            elif line.startswith("f "):
                corners = [c.split("/") for c in line.split()[1:]]
                vi = [int(c[0]) for c in corners]
                ti = [int(c[1]) if len(c) > 1 and c[1] else 0 for c in corners]
                for k in range(1, len(vi) - 1):
                    F.append((vi[0], vi[k], vi[k + 1]))
                    FT.append((ti[0], ti[k], ti[k + 1]))
                    FM.append(current)
            elif line.startswith("usemtl"):
                name = line.split(maxsplit=1)[1].strip() if len(line.split()) > 1 else ""
                if name not in mat_names:
                    mat_names.append(name)
                current = mat_names.index(name)
            elif line.startswith("mtllib"):
                libs.append(line.split(maxsplit=1)[1].strip())
            elif line.startswith("# units:"):
                units = line.split(":", 1)[1].strip()
    if not V or not F:
        raise FacefitError(f"{path} has no vertices or faces: give a head mesh OBJ")
    try:
        vertices = np.asarray(V, np.float64)
        faces = np.asarray(F, np.int64)
        uv = np.asarray(VT, np.float64) if VT else None
    except ValueError as exc:
        raise FacefitError(f"{path} has a malformed number ({exc}): re-export the OBJ") from None
    n = len(vertices)
    faces = np.where(faces < 0, faces + n, faces - 1)
    if faces.min() < 0 or faces.max() >= n:
        raise FacefitError(f"{path} has a face index outside its {n} vertices: re-export the OBJ")
    ft = np.asarray(FT, np.int64)
    face_uv = None
    if uv is not None and (ft != 0).all():
        ft = np.where(ft < 0, ft + len(uv), ft - 1)
        if ft.min() < 0 or ft.max() >= len(uv):
            raise FacefitError(f"{path} has a texture index outside its {len(uv)} vt lines: re-export the OBJ")
        face_uv = uv[ft]
    fm = np.asarray(FM, np.int64)
    if (fm < 0).any():
        mat_names.append("")
        fm = np.where(fm < 0, len(mat_names) - 1, fm)
    maps: dict[str, Path] = {}
    declared_order: list[str] = []
    for lib in libs:
        mtl = path.parent / lib
        if not mtl.is_file():
            continue
        name = None
        for line in mtl.read_text(errors="replace").splitlines():
            parts = line.strip().split(maxsplit=1)
            if len(parts) == 2 and parts[0] == "newmtl":
                name = parts[1].strip()
                declared_order.append(name)
            elif len(parts) == 2 and parts[0].lower() == "map_kd" and name is not None:
                # options such as -s 1 1 1 come first: the file name is the last word
                maps[name] = mtl.parent / parts[1].strip().replace("\\", "/").split()[-1]
    # materials in the material library's order (the writer's own), then any it does not list
    declared = [m for m in declared_order if m in mat_names] + [m for m in mat_names if m not in declared_order]
    remap = np.array([declared.index(m) for m in mat_names], np.int64)
    images = {m: read_image_rgb(maps[m]) for m in declared if m in maps and maps[m].is_file()}
    return TexturedHead(vertices, faces, face_uv, remap[fm], declared, images, units)
