"""The cylindrical parameterisation of the generic head (paper section 6.1): u = longitude, v = height.

The cylinder's axis is the head frame's vertical through the tragions' midpoint (GenericHead.cylinder);
u = 0 (and 1) at the back of the head, 0.25 at the subject's right, 0.5 at the front, 0.75 at the
left, so the face sits in the middle of the image as in the paper's Fig. 10. A triangle that
crosses the seam at the back gets its own copy of its small-u corners' u, shifted by +1: its u then
runs past 1 and a renderer's repeating texture wraps it onto the image's first columns.
Everything is per face corner, (m, 3, 2), because of that seam.
"""
from __future__ import annotations

import numpy as np

from ..errors import FacefitError


def cylinder_axes(head_vertices: np.ndarray) -> dict[str, np.ndarray]:
    """The texture cylinder of a head in the generic topology (head_vertices (n, 3) mm).

    Returns dict(axis_point (3,), axis_dir (3,) up, seam_dir (3,) to the back, side_dir (3,) to the
    subject's right), from the head's own landmarks (the tragions and orbitales)."""
    from ..generic import load_generic_head

    head = load_generic_head()
    V = np.asarray(head_vertices, np.float64)
    if V.shape != head.vertices.shape:
        raise FacefitError(f"the cylinder needs a head in the generic topology ({head.n_vertices} vertices), "
                           f"got {V.shape}: give a fit or the generic head")
    c = head.cylinder(V)
    c["side_dir"] = np.cross(c["axis_dir"], c["seam_dir"])  # up x back = the subject's right
    return c


def cylindrical_coordinates(points: np.ndarray, axes: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u (k,) in [0, 1), height (k,) mm along the axis, radius (k,) mm from it) of points (k, 3)."""
    p = np.asarray(points, np.float64) - axes["axis_point"]
    h = p @ axes["axis_dir"]
    a, b = p @ axes["seam_dir"], p @ axes["side_dir"]
    u = np.mod(np.arctan2(b, a) / (2.0 * np.pi), 1.0)
    return u, h, np.hypot(a, b)


def height_range(head_vertices: np.ndarray, axes: dict[str, np.ndarray]) -> tuple[float, float]:
    """(lowest, highest) height (mm) of the head's vertices along the axis: v's span."""
    h = (np.asarray(head_vertices, np.float64) - axes["axis_point"]) @ axes["axis_dir"]
    return float(h.min()), float(h.max())


def seam_faces(face_u: np.ndarray) -> np.ndarray:
    """(m,) bool: faces whose corners' u (m, 3) span more than half the longitude (they cross the seam)."""
    return (face_u.max(1) - face_u.min(1)) > 0.5


def cylindrical_face_uv(head_vertices: np.ndarray, faces: np.ndarray, cfg=None) -> np.ndarray:
    """(m, 3, 2) texture coordinates per face corner, u = longitude, v = height (v up, in [v_margin,
    1 - v_margin]) of a head in the generic topology (head_vertices (n, 3) mm, faces (m, 3) int).

    Pass the generic head's own vertices (load_generic_head().vertices) for the texture every fit
    and synthesised head shares (the paper's parameterisation of the generic mesh). cfg: the
    [texture] TextureConfig (default: the configuration's). Corners of seam-crossing faces on the
    small-u side get u + 1 (so 1 <= u < 1.5 there): their own copy of the seam vertices' u."""
    from ..config import load_config, section
    from .config import TextureConfig

    cfg = cfg if cfg is not None else section(load_config(), "texture", TextureConfig)
    faces = np.asarray(faces, np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or (len(faces) and (faces.min() < 0 or faces.max() >= len(head_vertices))):
        raise FacefitError(f"faces must be (m, 3) indices into the {len(head_vertices)} vertices: check the mesh")
    axes = cylinder_axes(head_vertices)
    u, h, _ = cylindrical_coordinates(head_vertices, axes)
    lo, hi = height_range(head_vertices, axes)
    m = float(cfg.v_margin)
    v = m + (1.0 - 2.0 * m) * (h - lo) / max(hi - lo, 1e-9)
    fu = u[faces]
    seam = seam_faces(fu)
    fu[seam] = np.where(fu[seam] < 0.5, fu[seam] + 1.0, fu[seam])
    return np.stack([fu, v[faces]], axis=-1)


def texel_centres(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(u (height, width), v (height, width)) of the texel centres; row 0 is v = 1 (the image's top)."""
    u = (np.arange(width) + 0.5) / width
    v = 1.0 - (np.arange(height) + 0.5) / height
    return np.meshgrid(u, v)


def rasterize_face_uv(face_uv: np.ndarray, width: int, height: int,
                      priority: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Which face covers each texel of a (height, width) texture, and where (Embree ray casting of the
    flat texture mesh, no per-texel loop).

    face_uv (m, 3, 2) (u may pass 1 on seam faces: they are cast twice, once shifted by -1, so the
    image's first columns are covered too); priority (m,) float: where faces overlap in the texture
    (folds such as the ears), the highest wins. Returns (face (height*width,) int, -1 where none;
    bary (height*width, 3) float, the texel centre's barycentric coordinates in that face)."""
    import open3d as o3d

    face_uv = np.asarray(face_uv, np.float64)
    m = len(face_uv)
    pri = np.zeros(m) if priority is None else np.asarray(priority, np.float64)
    span = max(float(np.ptp(pri)) if m else 0.0, 1e-9)
    z = 1.0 + (pri - (pri.min() if m else 0.0)) / span  # in [1, 2]: the rays come from above
    over = np.flatnonzero(face_uv[:, :, 0].max(1) > 1.0)
    src = np.concatenate([np.arange(m), over])
    tri = face_uv[src].copy()
    tri[m:, :, 0] -= 1.0
    flat = np.concatenate([tri, np.repeat(z[src][:, None, None], 3, axis=1)], axis=2).reshape(-1, 3)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(flat.astype(np.float32), np.arange(len(flat), dtype=np.uint32).reshape(-1, 3))
    U, V = texel_centres(width, height)
    rays = np.zeros((width * height, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = U.ravel(), V.ravel(), 3.0, -1.0
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    hit = np.isfinite(ans["t_hit"].numpy())
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    face = np.where(hit, src[np.where(hit, prim, 0)], -1)
    buv = ans["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1.0 - buv[:, 0] - buv[:, 1], buv[:, 0], buv[:, 1]], 1)
    bary[~hit] = 0.0
    return face, bary
