"""Eye textures: a chart of its own for each closed eye socket of the generic head (beyond the paper).

The generic head closes its eyes with sockets 20-40 mm behind the eye corners (fill.socket_faces).
In the cylinder their walls are nearly radial: they fold under the eyelids, which take most of
their texels, so a rendered eye showed lid and filled skin colours, never the iris. Here each
socket gets its own material, as the ears do: its faces are charted by their frontal projection
(the generic head frame's x, y), and each texel of the chart reads the scan straight in front of
its point on the fitted socket (a ray along the head frame's forward axis, within
eye_chart_reach_mm): the opening shows the scanned eye as seen from the front, iris included.
Texels whose ray meets no scan take the nearest seen texel's colour; a socket whose chart sees
less than eye_chart_min_seen of its texels is left to the cylinder.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np


@dataclass(frozen=True)
class EyeTexture:
    """One eye's texture: side "l" / "r" (the subject's own); faces (k,) int into the generic head's
    faces that take it; face_uv (k, 3, 2) float in [0, 1] (v up) per face corner; image (h, w, 3)
    uint8; report (output only: seen share, image size)."""

    side: str
    faces: np.ndarray
    face_uv: np.ndarray
    image: np.ndarray
    report: dict = field(default_factory=dict)

    @property
    def material(self) -> str:
        return f"eye_{self.side}"


@dataclass(frozen=True)
class EyeChart:
    """The fixed chart of one socket on the generic head: faces (k,), face_uv (k, 3, 2), the image
    size (width, height) and each texel's face (width * height,) int (-1 none) and barycentric
    coordinates (width * height, 3), the frontmost face winning where faces overlap."""

    side: str
    faces: np.ndarray
    face_uv: np.ndarray
    size: tuple
    texel_face: np.ndarray
    texel_bary: np.ndarray


@lru_cache(maxsize=4)
def eye_charts(px_per_mm: float) -> tuple:
    """(EyeChart of the left eye, of the right), px_per_mm texels per mm of the frontal projection."""
    from ..generic import load_generic_head
    from .cylinder import rasterize_face_uv
    from .fill import socket_faces

    head = load_generic_head()
    T = head.head_frame()
    P = head.vertices @ T[:3, :3].T + T[:3, 3]
    sock = socket_faces(head)
    charts = []
    for side, sign in (("l", 1.0), ("r", -1.0)):
        faces = np.flatnonzero(sock & (sign * P[head.faces].mean(1)[:, 0] > 0))
        xy = P[head.faces[faces]][..., :2]  # (k, 3, 2) frontal projection, x to the subject's left
        lo, hi = xy.reshape(-1, 2).min(0), xy.reshape(-1, 2).max(0)
        w, h = (int(np.ceil((hi - lo)[j] * px_per_mm)) + 2 for j in (0, 1))
        # a texel of margin all round; the image's u runs with x on both sides (a frontal view)
        face_uv = np.stack([(1.0 + (xy[..., 0] - lo[0]) * px_per_mm) / w, (1.0 + (xy[..., 1] - lo[1]) * px_per_mm) / h], -1)
        front = P[head.faces[faces]][..., 2].mean(1)
        face, bary = rasterize_face_uv(face_uv, w, h, front)
        charts.append(EyeChart(side, faces, face_uv, (w, h), np.where(face >= 0, faces[np.maximum(face, 0)], -1), bary))
    return tuple(charts)


def eye_textures(fit_vertices: np.ndarray, faces: np.ndarray, lookup, cfg, forward: np.ndarray) -> list[EyeTexture]:
    """The eye textures of a fit (fit_vertices (n, 3) in the generic topology, faces (m, 3), the scan's
    frame) from its scan (lookup, fill.ScanLookup with the colour image), forward (3,) the fit's head
    frame forward axis in the scan's frame. cfg: TextureConfig. Sockets that see too little are left out."""
    from .binding import sample_image
    from .morph import fill_gutters

    out = []
    f = np.asarray(forward, np.float64) / np.linalg.norm(forward)
    for chart in eye_charts(float(cfg.eye_chart_px_per_mm)):
        w, h = chart.size
        hit = np.flatnonzero(chart.texel_face >= 0)
        corners = faces[chart.texel_face[hit]]
        b = chart.texel_bary[hit]
        points = (b[:, 0:1] * fit_vertices[corners[:, 0]] + b[:, 1:2] * fit_vertices[corners[:, 1]]
                  + b[:, 2:3] * fit_vertices[corners[:, 2]])
        uv, dist = lookup.uv_at(points, np.tile(f, (len(points), 1)), float(cfg.eye_chart_reach_mm))
        seen = dist <= cfg.eye_chart_reach_mm
        share = float(seen.mean()) if len(seen) else 0.0
        if share < cfg.eye_chart_min_seen:
            continue
        img = np.zeros((h * w, 3), np.float32)
        img[hit[seen]] = sample_image(lookup.image, uv[seen]) * 255.0
        known = np.zeros(h * w, bool)
        known[hit[seen]] = True
        img = fill_gutters(np.clip(img + 0.5, 0, 255).astype(np.uint8).reshape(h, w, 3), known.reshape(h, w))
        # rasterize_face_uv's texels run row by row from the top (v = 1): the image's own order
        out.append(EyeTexture(chart.side, chart.faces, chart.face_uv, img,
                              {"seen": round(share, 4), "size": [w, h]}))
    return out


def eye_textures_of_images(images: dict, px_per_mm: float) -> list[EyeTexture]:
    """The eye textures of eye images {side "l" / "r": (h, w, 3) uint8} on the generic head's eye charts
    (eye_charts(px_per_mm)): a person's eye_l.png / eye_r.png, or their mean (texture.mean), for any head
    in the generic topology (a synthesised one). FacefitError when an image is not its chart's size."""
    from ..errors import FacefitError

    out = []
    for chart in eye_charts(float(px_per_mm)):
        if chart.side not in images:
            continue
        img = np.asarray(images[chart.side])
        w, h = chart.size
        if img.dtype != np.uint8 or img.shape != (h, w, 3):
            raise FacefitError(f"the eye_{chart.side} texture is {img.dtype} {img.shape}, its chart at "
                               f"eye_chart_px_per_mm = {px_per_mm:g} is ({h}, {w}, 3) uint8: texture the heads with "
                               "this [texture] eye_chart_px_per_mm, or set the one they were made with")
        out.append(EyeTexture(chart.side, chart.faces, chart.face_uv, img))
    return out
