"""Morphing between two heads in the generic topology (paper section 7, the morph figure).

Every fitted, processed or synthesised head shares the generic head's vertices and faces, so a morph
is a per-vertex blend of the two shapes (after normalising both rigidly, rotation + translation, onto
the generic head, as the shape model does) and a cross-dissolve of their textures texel by texel in
one common texture layout:

- the layout is A's (a `facefit process` / `texture` head.obj: its per-corner uv and its materials,
  e.g. the cylindrical head texture and the two ear textures), else B's, else MakeHuman's own uv of
  the generic head (one image);
- a head whose texture is in another layout is resampled into it through the shared topology (the
  same face, the same barycentric point); a fit's colours (the scan's pixels at its bound vertices,
  harmonically filled elsewhere) and a synthesised head's vertex colours are baked into it.

Head folders: `facefit fit` output (fit.npz), `facefit process` / `texture` output (head.obj + head.mtl
+ images) or `facefit synthesize` output (head.ply).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FacefitError
from ..mesh import Mesh, procrustes, uniform_laplacian
from .binding import sample_image
from .cylinder import rasterize_face_uv
from .ears_config import MorphConfig

HEAD_KINDS = ("process", "fit", "synthesized")


@dataclass(frozen=True)
class Layout:
    """A texture layout over the generic head's faces: face_uv (m, 3, 2) float (v up; u may run past 1
    at a cylindrical seam, wrapping); face_material (m,) int; names (k,) material names; sizes (k,)
    (width, height) of each material's image."""

    face_uv: np.ndarray
    face_material: np.ndarray
    names: tuple
    sizes: tuple


@dataclass(frozen=True)
class MorphHead:
    """One end of a morph: vertices (n, 3) mm; layout (Layout or None) and images (one (h, w, 3) uint8
    per material) when the head has a texture; vertex_colors (n, 3) float in [0, 1] or None; kind in
    HEAD_KINDS; source the folder; notes (warnings for the report)."""

    vertices: np.ndarray
    layout: Layout | None
    images: tuple
    vertex_colors: np.ndarray | None
    kind: str
    source: str
    notes: tuple = ()


# --------------------------------------------------------------------------------------------------
# OBJ with per-corner uv and materials (read back by export.read_textured_obj)
def write_textured_obj(obj_path: Path, vertices: np.ndarray, faces: np.ndarray, layout: Layout, images: list,
                       image_names: list[str]) -> list[Path]:
    """Write obj_path (+ .mtl beside it, + images named image_names, PNG, in the same folder): the
    mesh (vertices (n, 3) mm, faces (m, 3)) with per-corner uv and one material per layout material.
    Each file atomically. Returns the files written."""
    from ..io.images import encode_png
    from ..pipeline.cache import atomic_write_bytes, atomic_write_text

    obj_path = Path(obj_path)
    mtl_path = obj_path.with_suffix(".mtl")
    written = []
    mtl = ["# facefit morph frame"]
    for name, img, fname in zip(layout.names, images, image_names):
        written.append(atomic_write_bytes(obj_path.parent / fname, encode_png(img)))
        mtl += [f"newmtl {name}", "Ka 1 1 1", "Kd 1 1 1", "Ks 0 0 0", "illum 1", f"map_Kd {fname}"]
    written.append(atomic_write_text(mtl_path, "\n".join(mtl) + "\n"))
    m = len(faces)
    lines = [f"# facefit morph frame, units mm\nmtllib {mtl_path.name}\n"]
    lines.append("".join(f"v {x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in vertices))
    # one vt per distinct uv (corners that share a texel position share a line)
    uv, inv = np.unique(np.round(layout.face_uv.reshape(-1, 2), 6), axis=0, return_inverse=True)
    lines.append("".join(f"vt {u:.6f} {v:.6f}\n" for u, v in uv))
    corner = inv.reshape(m, 3) + 1
    # faces in their own order (a reader gets the generic order back), usemtl wherever the material changes
    fm = layout.face_material
    starts = np.flatnonzero(np.r_[True, fm[1:] != fm[:-1]])
    for s, e in zip(starts, np.r_[starts[1:], m]):
        lines.append(f"usemtl {layout.names[fm[s]]}\n")
        fv, ft = faces[s:e] + 1, corner[s:e]
        lines.append("".join(f"f {a}/{p} {b}/{q} {c}/{r}\n" for (a, b, c), (p, q, r) in zip(fv, ft)))
    written.append(atomic_write_text(obj_path, "".join(lines)))
    return written


# --------------------------------------------------------------------------------------------------
# texture space
def fill_gutters(image: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """image (h, w, 3) with every texel outside `covered` (h, w) bool given its nearest covered texel's
    colour, so that filtering at a chart's border does not bleed the background in."""
    from scipy.ndimage import distance_transform_edt

    if covered.all() or not covered.any():
        return image
    _, (iy, ix) = distance_transform_edt(~covered, return_indices=True)
    return image[iy, ix]


class _LazyRasters:
    """A layout's per-material rasters (face, barycentric, covered: cylinder.rasterize_face_uv, the
    texture step's own), each made on first use only. Where faces overlap in a chart, the texture
    step's rule decides (fill.overlap_priority: the outer sheet, not the ears), so a head baked into
    a facefit texture's layout takes the surface that texture shows there."""

    def __init__(self, layout: Layout):
        self.layout, self.done, self.priority = layout, {}, None

    def __getitem__(self, k: int):
        if k not in self.done:
            if self.priority is None:
                from ..generic import load_generic_head
                from .fill import overlap_priority

                self.priority = overlap_priority(load_generic_head())
            lay = self.layout
            w, h = lay.sizes[k]
            sel = np.flatnonzero(lay.face_material == k)
            face, bary = rasterize_face_uv(lay.face_uv[sel], int(w), int(h), self.priority[sel])
            face = np.where(face >= 0, sel[np.maximum(face, 0)], -1)
            self.done[k] = (face, bary, (face >= 0).reshape(int(h), int(w)))
        return self.done[k]


def head_in_layout(head: MorphHead, layout: Layout, faces: np.ndarray, rasters, grey) -> list[np.ndarray]:
    """The head's colour as one (h, w, 3) uint8 image per material of `layout` (taken as it is where the
    head has the same chart, else resampled through the shared faces, baked from vertex colours or
    grey). rasters: _LazyRasters(layout)."""
    out = []
    for k, (w, h) in enumerate(layout.sizes):
        sel = layout.face_material == k
        if head.layout is not None and layout.names[k] in head.layout.names:
            j = head.layout.names.index(layout.names[k])
            if head.layout.sizes[j] == (w, h) and np.array_equal(head.layout.face_material == j, sel) \
                    and np.allclose(head.layout.face_uv[sel], layout.face_uv[sel], atol=1e-6):
                out.append(np.asarray(head.images[j]))  # the same chart: texel by texel, no resampling
                continue
        face, bary, covered = rasters[k]
        col = np.zeros((h * w, 3))
        hit = face >= 0
        f, b = face[hit], bary[hit]
        if head.layout is not None:
            uv = np.einsum("ij,ijk->ik", b, head.layout.face_uv[f])
            mat = head.layout.face_material[f]
            c = np.zeros((len(f), 3))
            for k, img in enumerate(head.images):
                s = mat == k
                c[s] = sample_image(img, uv[s]) * 255 if img is not None else np.asarray(grey) * 255
            col[hit] = c
        elif head.vertex_colors is not None:
            col[hit] = np.einsum("ij,ijk->ik", b, head.vertex_colors[faces[f]]) * 255
        else:
            col[hit] = np.asarray(grey) * 255
        img = np.clip(col.reshape(h, w, 3) + 0.5, 0, 255).astype(np.uint8)
        out.append(fill_gutters(img, covered))
    return out


def makehuman_layout(size: tuple[int, int]) -> Layout:
    """One-image layout from MakeHuman's uv of the generic head, stretched over the head's part of it;
    the faces closing the mouth (no MakeHuman uv) take their corners' uv elsewhere on the head."""
    from ..generic import load_generic_head

    head = load_generic_head()
    fuv = head.face_uv.copy()
    none = (np.abs(fuv).sum((1, 2)) == 0)
    vuv = np.full((head.n_vertices, 2), np.nan)
    vuv[head.faces[~none].ravel()] = fuv[~none].reshape(-1, 2)
    for f in np.flatnonzero(none):
        c = vuv[head.faces[f]]
        known = np.isfinite(c).all(1)
        fuv[f] = np.where(known[:, None], c, np.nanmean(c[known], 0) if known.any() else 0.0)
    flat = fuv.reshape(-1, 2)
    lo, hi = flat.min(0), flat.max(0)
    pad = 2.0 / min(size)
    fuv = pad + (1 - 2 * pad) * (fuv - lo) / np.maximum(hi - lo, 1e-9)
    return Layout(fuv, np.zeros(len(fuv), np.int64), ("head",), (tuple(int(s) for s in size),))


# --------------------------------------------------------------------------------------------------
# reading heads
def _same_faces(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two (m, 3) face arrays hold the same triangles, in any order and corner rotation."""
    if a.shape != b.shape:
        return False
    ka, kb = np.sort(a, 1), np.sort(b, 1)
    return np.array_equal(ka[np.lexsort(ka.T[::-1])], kb[np.lexsort(kb.T[::-1])])


def _generic_check(vertices: np.ndarray, faces: np.ndarray | None, what: str) -> None:
    from ..generic import load_generic_head

    head = load_generic_head()
    if vertices.shape != head.vertices.shape:
        raise FacefitError(f"{what} has {len(vertices)} vertices, the generic head {head.n_vertices}: morph needs two "
                           "heads in the generic topology (facefit fit, process or synthesize output)")
    if faces is not None and not _same_faces(faces, head.faces):
        raise FacefitError(f"{what} has the generic head's vertex count but other faces: morph needs two heads in "
                           "the generic topology (facefit fit, process or synthesize output)")


def fit_vertex_colors(fit, texture: np.ndarray) -> np.ndarray:
    """(n, 3) float in [0, 1]: the scan's colour at the fit's bound vertices (its uv), harmonically
    filled (uniform Laplacian) over the unbound ones."""
    import scipy.sparse.linalg as spla

    n = len(fit.vertices)
    ok = fit.bound & np.isfinite(fit.uv).all(1)
    col = np.zeros((n, 3))
    if not ok.any():
        return np.full((n, 3), 0.7)
    col[ok] = sample_image(texture, fit.uv[ok])
    free = np.flatnonzero(~ok)
    if len(free):
        L = uniform_laplacian(n, fit.faces).tocsr()
        Lff = L[free][:, free].tocsc()
        rhs = -L[free][:, np.flatnonzero(ok)] @ col[ok]
        col[free] = spla.splu(Lff).solve(rhs) if Lff.shape[0] else col[free]
    return np.clip(col, 0, 1)


def scan_texture(path: Path) -> np.ndarray | None:
    """The colour image (h, w, 3) uint8 of a scan file, or None. An OBJ's is found through its mtllib
    lines without parsing its geometry (the reader read_scan uses: io.obj.read_obj_texture); other
    formats are read whole (facefit.io.read_scan)."""
    import re

    from ..io import read_scan
    from ..io.obj import read_obj_texture

    path = Path(path)
    if path.suffix.lower() == ".obj":
        libs = [m.decode("utf-8", "replace").strip() for m in re.findall(rb"^mtllib[ \t]+(.+?)\s*$", path.read_bytes(), re.M)]
        return read_obj_texture(path, libs, [])
    mesh, _ = read_scan(path, check_size=False)
    return mesh.texture


def _scan_texture_of_fit(folder: Path, report: dict) -> tuple[np.ndarray | None, str | None]:
    """The colour image of the scan a fit was made from (report.json's scan path, as given or beside
    the fit folder), or (None, why not)."""
    from ..pipeline.layout import scan_named_in_report

    path = (report.get("scan") or {}).get("path")
    if not path:
        return None, "the fit's report names no scan"
    p = scan_named_in_report(folder, report)
    if p is None:
        return None, f"its scan {path} is not found"
    try:
        tex = scan_texture(p)
    except FacefitError as exc:
        return None, f"its scan {p} could not be read ({exc})"
    if tex is None:
        return None, f"its scan {p} has no texture"
    return tex, None


def load_head(folder: str | Path) -> MorphHead:
    """One head folder: a process / texture output (head.obj), a fit (fit.npz) or a synthesised head
    (head.ply), checked to be in the generic topology."""
    from ..generic import load_generic_head

    folder = Path(folder)
    if not folder.is_dir():
        raise FacefitError(f"head folder {folder} not found: give a facefit fit, process or synthesize output folder")
    head = load_generic_head()
    if (folder / "head.obj").is_file():
        from .export import read_textured_obj

        obj = read_textured_obj(folder / "head.obj")
        V, F, fuv, fm, names = obj.vertices, obj.faces, obj.face_uv, obj.face_material, obj.materials
        images = [obj.images.get(n) for n in names]
        _generic_check(V, None, str(folder / "head.obj"))
        if not np.array_equal(F, head.faces):
            _generic_check(V, F, str(folder / "head.obj"))
            # the same faces in another order or rotation: bring the per-corner data into the generic order
            key = {tuple(sorted(f)): i for i, f in enumerate(F.tolist())}
            order = np.array([key[tuple(sorted(f))] for f in head.faces.tolist()])
            # corner k of generic face g is the corner of the file's face holding the same vertex
            Fo = F[order]
            idx = np.argmax(Fo[:, None, :] == head.faces[:, :, None], axis=2)  # (m, 3)
            fuv = None if fuv is None else fuv[order][np.arange(len(order))[:, None], idx]
            fm = fm[order]
        if fuv is None:
            return MorphHead(V, None, (), None, "process", str(folder), ("head.obj has no texture coordinates",))
        notes = tuple(f"material {n!r} has no image (grey)" for n, im in zip(names, images) if im is None)
        grey = np.full((8, 8, 3), 190, np.uint8)
        images = [im if im is not None else grey for im in images]
        layout = Layout(fuv, fm, tuple(names), tuple((im.shape[1], im.shape[0]) for im in images))
        return MorphHead(V, layout, tuple(images), None, "process", str(folder), notes)
    if (folder / "fit.npz").is_file():
        from ..register.fit import FitResult

        fit = FitResult.load(folder)
        _generic_check(fit.vertices, fit.faces, str(folder / "fit.npz"))
        report = json.loads((folder / "report.json").read_text()) if (folder / "report.json").is_file() else {}
        tex, why = _scan_texture_of_fit(folder, report)
        if tex is None:
            return MorphHead(fit.vertices, None, (), None, "fit", str(folder), (f"grey: {why}",))
        return MorphHead(fit.vertices, None, (), fit_vertex_colors(fit, tex), "fit", str(folder))
    if (folder / "head.ply").is_file():
        from ..io import read_mesh

        mesh = read_mesh(folder / "head.ply")
        _generic_check(mesh.vertices, mesh.faces if len(mesh.faces) else None, str(folder / "head.ply"))
        return MorphHead(mesh.vertices, None, (), mesh.vertex_colors, "synthesized", str(folder),
                         () if mesh.vertex_colors is not None else ("grey: head.ply has no vertex colours",))
    raise FacefitError(f"{folder} holds no head.obj, fit.npz or head.ply: give a facefit fit, process or synthesize "
                       "output folder")


# --------------------------------------------------------------------------------------------------
def normalise_rigidly(vertices: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(n, 3) vertices moved by the least-squares rotation + translation onto reference (n, 3)."""
    T = procrustes(vertices, reference)
    return vertices @ T[:3, :3].T + T[:3, 3]


def render_textured(vertices: np.ndarray, faces: np.ndarray, layout: Layout, images: list, view: str,
                    size: int, center: np.ndarray, extent: float, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """(size, size, 3) uint8 render (facefit.render, smooth shading) of a mesh with per-corner uv and
    several images: the images are stacked into one atlas (each followed by a copy of its left half,
    for u past 1 at a cylindrical seam) and the vertices split where their atlas uv differ."""
    from ..render import render

    bands, offs = [], []
    W = max(int(1.5 * im.shape[1]) + 1 for im in images)
    y = 0
    for im in images:
        h, w = im.shape[:2]
        band = np.concatenate([im, im[:, : w // 2 + 1]], 1)
        band = np.pad(band, ((0, 0), (0, W - band.shape[1]), (0, 0)), mode="edge")
        bands.append(band)
        offs.append((y, w, h))
        y += h
    atlas = np.concatenate(bands, 0)
    H = atlas.shape[0]
    uv = layout.face_uv.reshape(-1, 2).copy()
    mat = np.repeat(layout.face_material, 3)
    out = np.empty_like(uv)
    for k, (y0, w, h) in enumerate(offs):
        s = mat == k
        out[s, 0] = uv[s, 0] * w / W
        out[s, 1] = 1.0 - (y0 + (1.0 - uv[s, 1]) * h) / H
    # one render vertex per distinct (vertex, atlas uv): shared across faces, so the shading is smooth
    key = np.column_stack([faces.reshape(-1).astype(np.float64), np.round(out, 7)])
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    mesh = Mesh(vertices[uniq[:, 0].astype(np.int64)], inv.reshape(-1, 3), uv=uniq[:, 1:], texture=atlas)
    return render(mesh, view=view, size=(size, size), center=center, extent=extent, mode="color", smooth=True, up=up)


def _check_out(out: Path, a: Path, b: Path) -> None:
    """Refuse an --out that is a file, holds an input, or is a non-empty folder other than an earlier
    morph's (the whole folder is replaced: nothing else may be lost)."""
    from ..pipeline.cache import check_writable_folder

    check_writable_folder(out, "--out", marker="morph.json", make=False)
    o = out.resolve()
    for head in (a, b):
        h = head.resolve()
        if h == o or o in h.parents:
            raise FacefitError(f"--out {out} holds the input head {head}: give a new folder")


def morph(a_dir: str | Path, b_dir: str | Path, frames: int, out_dir: str | Path, cfg: MorphConfig,
          video: str | None = None, render_frames: bool = True) -> dict:
    """Write the morph from head A to head B into out_dir: frame_000.obj .. (each with its .mtl and
    PNG textures; frame 0 is A, frame frames-1 is B), frame_000.png .. (renders) and morph.gif and/or
    morph.mp4, and morph.json (the report, also returned). Nothing is left half-written: the folder
    appears complete or not at all."""
    import cv2

    from ..generic import load_generic_head
    from ..io.images import encode_png
    from ..pipeline.cache import atomic_dir, atomic_write_json

    t0 = time.perf_counter()
    a_dir, b_dir, out = Path(a_dir), Path(b_dir), Path(out_dir)
    if not isinstance(frames, int) or frames < 2:
        raise FacefitError(f"--frames {frames}: a morph needs at least 2 frames (A and B)")
    video = video or cfg.video
    _check_out(out, a_dir, b_dir)
    A, B = load_head(a_dir), load_head(b_dir)
    generic = load_generic_head()
    faces = generic.faces
    VA, VB = normalise_rigidly(A.vertices, generic.vertices), normalise_rigidly(B.vertices, generic.vertices)
    layout = A.layout or B.layout or makehuman_layout(tuple(cfg.texture_size))
    layout_from = "A" if A.layout is not None else "B" if B.layout is not None else "makehuman"
    t1 = time.perf_counter()
    rasters = _LazyRasters(layout)
    IA = head_in_layout(A, layout, faces, rasters, cfg.grey)
    IB = head_in_layout(B, layout, faces, rasters, cfg.grey)
    t2 = time.perf_counter()
    both = np.concatenate([VA, VB])
    center = both.mean(0)
    extent = 1.1 * float(np.linalg.norm(both.max(0) - both.min(0))) / np.sqrt(2)
    report = {"a": {"folder": str(a_dir), "kind": A.kind, "notes": list(A.notes)},
              "b": {"folder": str(b_dir), "kind": B.kind, "notes": list(B.notes)},
              "frames": frames, "layout": layout_from, "materials": list(layout.names),
              "rigid_offset_mm": round(float(np.linalg.norm(VA - VB, axis=1).mean()), 3)}
    renders = []
    from tqdm import tqdm

    with atomic_dir(out) as tmp:
        for i in tqdm(range(frames), desc="morph", unit="frame", file=sys.stderr, dynamic_ncols=True,
                      mininterval=0.5, disable=None):
            t = i / (frames - 1)
            V = (1 - t) * VA + t * VB
            imgs = [np.clip((1 - t) * a.astype(np.float32) + t * b.astype(np.float32) + 0.5, 0, 255).astype(np.uint8)
                    for a, b in zip(IA, IB)]
            names = [f"frame_{i:03d}_{n or 'material'}.png" for n in layout.names]
            write_textured_obj(tmp / f"frame_{i:03d}.obj", V, faces, layout, imgs, names)
            if render_frames:
                views = [render_textured(V, faces, layout, imgs, v, cfg.render_size, center, extent)
                         for v in cfg.render_views]
                frame = np.concatenate(views, 1)
                (tmp / f"frame_{i:03d}.png").write_bytes(encode_png(frame))
                renders.append(frame)
        if render_frames and video in ("gif", "both"):
            anim = cv2.Animation()
            anim.frames = [np.ascontiguousarray(f[..., ::-1]) for f in renders]
            anim.durations = [int(cfg.gif_frame_ms)] * len(renders)
            anim.loop_count = 0
            if not cv2.imwriteanimation(str(tmp / "morph.gif"), anim):
                raise FacefitError("OpenCV could not write morph.gif: use --video mp4")
        if render_frames and video in ("mp4", "both"):
            h, w = renders[0].shape[:2]
            writer = cv2.VideoWriter(str(tmp / "morph.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), float(cfg.mp4_fps), (w, h))
            if not writer.isOpened():
                raise FacefitError("OpenCV has no mp4v encoder here: use --video gif")
            for f in renders:
                writer.write(np.ascontiguousarray(f[..., ::-1]))
            writer.release()
        report["seconds"] = {"read": round(t1 - t0, 3), "textures": round(t2 - t1, 3),
                             "frames": round(time.perf_counter() - t2, 3), "total": round(time.perf_counter() - t0, 3)}
        atomic_write_json(tmp / "morph.json", report)
    for h, name in ((A, "A"), (B, "B")):
        for note in h.notes:
            print(f"morph: {name} ({h.source}): {note}", file=sys.stderr)
    return report


def with_ears(layout: Layout, images: list, ears: list) -> tuple[Layout, list]:
    """A layout and its images with the ear faces moved onto their own ear textures (EarTexture list
    from facefit.texture.ears.ear_textures): one more material per ear, named ear_<side>."""
    fuv, fm = layout.face_uv.copy(), layout.face_material.copy()
    names, sizes, imgs = list(layout.names), list(layout.sizes), list(images)
    for e in ears:
        fuv[e.faces], fm[e.faces] = e.face_uv, len(names)
        names.append(f"ear_{e.side}")
        sizes.append((e.image.shape[1], e.image.shape[0]))
        imgs.append(e.image)
    return Layout(fuv, fm, tuple(names), tuple(sizes)), imgs


def fit_textured(fit, texture: np.ndarray, ears: list, size: tuple[int, int] = (512, 512)) -> tuple[Layout, list]:
    """A fit's appearance for pictures and tests: its scan colours baked into MakeHuman's uv layout
    (size (w, h)) and its ear textures on the ear faces. Returns (layout, images)."""
    base = makehuman_layout(size)
    head = MorphHead(fit.vertices, None, (), fit_vertex_colors(fit, texture), "fit", "")
    img = head_in_layout(head, base, fit.faces, _LazyRasters(base), (0.5, 0.5, 0.5))
    return with_ears(base, img, ears)
