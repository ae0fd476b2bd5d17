"""Pictures of textured heads with the toolkit's own renderer (facefit.render): the materials are put
side by side in one atlas (the skin texture with a wrapped copy of its first columns, so the faces
across the seam, whose u runs past 1, read the right texels)."""
from __future__ import annotations

import numpy as np

from ..mesh import Mesh


def atlas_mesh(vertices: np.ndarray, faces: np.ndarray, materials: list) -> Mesh:
    """One Mesh (a vertex per face corner, per-vertex uv, one texture) showing every material."""
    import cv2

    h = max(m.image.shape[0] for m in materials)
    tiles, spans = [], []
    x = 0
    for m in materials:
        img = m.image
        if img.shape[0] != h:
            img = cv2.resize(img, (max(1, round(img.shape[1] * h / img.shape[0])), h), interpolation=cv2.INTER_LINEAR)
        w = img.shape[1]
        extra = img[:, : max(1, w // 2)] if m.name == "skin" else img[:, :0]
        tiles.append(np.concatenate([img, extra], 1))
        spans.append((x, w))
        x += w + extra.shape[1]
    atlas = np.concatenate(tiles, 1)
    W = atlas.shape[1]
    corner_v, UV = [], []
    for m, (x0, w) in zip(materials, spans):
        corner_v.append(faces[m.faces].reshape(-1))
        uv = m.face_uv.reshape(-1, 2).copy()
        uv[:, 0] = (x0 + uv[:, 0] * w) / W
        UV.append(uv)
    corner_v, UV = np.concatenate(corner_v), np.concatenate(UV)
    # one render vertex per distinct (vertex, atlas uv): split only at seams, so smooth shading works
    key = np.round(np.column_stack([corner_v, UV * 1e6]), 0)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    first = np.zeros(len(uniq), np.int64)
    first[inv.ravel()] = np.arange(len(inv.ravel()))
    return Mesh(vertices[corner_v[first]], inv.reshape(-1, 3), uv=UV[first], texture=np.ascontiguousarray(atlas))


def render_views(vertices: np.ndarray, faces: np.ndarray, materials: list, views=("front", "three_quarter", "left", "back"),
                 size=(360, 420), up=(0.0, 1.0, 0.0), frame: np.ndarray | None = None,
                 smooth: bool = True) -> list[np.ndarray]:
    """Renders of a textured head from the named views. frame: a 4x4 transform into a frame whose
    y is up and z forward (the head frame), so the named views are the head's own."""
    from ..mesh import apply_transform
    from ..render import render

    V = vertices if frame is None else apply_transform(frame, vertices)
    mesh = atlas_mesh(V, faces, materials)
    return [render(mesh, view=v, size=size, mode="color", up=up, smooth=smooth) for v in views]


def face_pixels(vertices: np.ndarray, faces: np.ndarray, which: np.ndarray, **view) -> np.ndarray:
    """(h, w) bool: the pixels of an orthographic render (facefit.render.render's view keywords: view, up,
    center, extent, size) where the mesh (vertices (n, 3), faces (m, 3)) shows one of the faces `which`
    (m,) bool, nearer faces hiding farther ones (the eye openings: texture.fill.socket_faces)."""
    from ..render import render

    colours = np.zeros((len(faces), 3))
    colours[np.asarray(which, bool)] = 1.0
    return render(Mesh(vertices, faces), face_colors=colours, **view).mean(2) > 100


def psnr_over(image: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(PSNR in dB of colours 0..1, mean colour distance 0..255) of image against reference, both (h, w, 3)
    uint8, over the pixels mask (h, w) bool."""
    d = (image[mask].astype(np.float64) - reference[mask]) / 255.0
    psnr = -10.0 * np.log10(max(float((d ** 2).mean()), 1e-12))
    return psnr, float(np.linalg.norm(d * 255.0, axis=1).mean())


def materials_layout(materials: list):
    """(texture.morph.Layout, images) of a head's materials (export.Material, together covering every
    face once): what morph.render_textured draws."""
    from .morph import Layout

    n = sum(len(m.faces) for m in materials)
    fuv, fm = np.zeros((n, 3, 2)), np.zeros(n, np.int64)
    for k, m in enumerate(materials):
        fuv[m.faces], fm[m.faces] = m.face_uv, k
    return (Layout(fuv, fm, tuple(m.name for m in materials), tuple((m.image.shape[1], m.image.shape[0])
                                                                    for m in materials)), [m.image for m in materials])
