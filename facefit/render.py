"""Headless renders by ray casting (Open3D RaycastingScene): shaded, coloured or textured meshes
with labelled points, for pictures in docs/ and for tests. No display or GPU needed."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .mesh import Mesh


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """3x3 camera rotation (rows: right, up, -forward) looking from eye to target."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-9:
        right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(right, fwd), -fwd])


def view_direction(name: str) -> np.ndarray:
    """Unit vector from the object towards the camera for 'front', 'left', 'right', 'back', 'top', 'three_quarter'."""
    dirs = {
        "front": (0, 0, 1), "back": (0, 0, -1), "left": (1, 0, 0), "right": (-1, 0, 0),
        "top": (0, 1, 0.01), "three_quarter": (0.6, 0.1, 0.8), "three_quarter_right": (-0.6, 0.1, 0.8),
    }
    d = np.asarray(dirs[name], np.float64)
    return d / np.linalg.norm(d)


def _sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    h, w = texture.shape[:2]
    x = np.clip((uv[:, 0] * (w - 1)).round().astype(int), 0, w - 1)
    y = np.clip(((1.0 - uv[:, 1]) * (h - 1)).round().astype(int), 0, h - 1)
    return texture[y, x, :3].astype(np.float64) / 255.0


def render(
    mesh: Mesh,
    view: str | np.ndarray = "front",
    size: tuple[int, int] = (480, 480),
    points: dict[str, np.ndarray] | np.ndarray | None = None,
    point_colors=None,
    labels: bool = False,
    color=(0.82, 0.72, 0.66),
    mode: str = "auto",
    up=(0.0, 1.0, 0.0),
    center: np.ndarray | None = None,
    extent: float | None = None,
    face_colors: np.ndarray | None = None,
    smooth: bool = False,
) -> np.ndarray:
    """An orthographic (h, w, 3) uint8 RGB image of `mesh`.

    view: a name (see view_direction) or a (3,) direction from the object to the camera.
    points: (k, 3) or {name: (3,)} drawn as dots where visible. mode: 'shaded', 'color' (vertex
    colours or texture, lightly shaded) or 'auto'. face_colors (m, 3) in [0, 1] paints triangles.
    smooth: interpolate vertex normals (Phong) instead of flat face normals, for noisy range scans.
    """
    import cv2
    import open3d as o3d

    w, h = size
    d = view_direction(view) if isinstance(view, str) else np.asarray(view, np.float64) / np.linalg.norm(view)
    c = mesh.vertices.mean(0) if center is None else np.asarray(center, np.float64)
    ext = extent or 1.1 * float(np.linalg.norm(mesh.vertices.max(0) - mesh.vertices.min(0))) / np.sqrt(2)
    R = look_at(c + d, c, up)
    scale = ext / min(w, h)
    xs = (np.arange(w) - w / 2 + 0.5) * scale
    ys = (h / 2 - np.arange(h) - 0.5) * scale
    X, Y = np.meshgrid(xs, ys)
    origins = c + d * 10 * ext + X[..., None] * R[0] + Y[..., None] * R[1]
    dirs = np.broadcast_to(-d, origins.shape)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32))
    rays = np.concatenate([origins, dirs], -1).reshape(-1, 6).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy()
    hit = np.isfinite(t)
    fid = ans["primitive_ids"].numpy().astype(np.int64)
    buv = ans["primitive_uvs"].numpy()
    img = np.full((h * w, 3), 1.0)
    bary = np.stack([1 - buv[hit, 0] - buv[hit, 1], buv[hit, 0], buv[hit, 1]], 1)
    tri = mesh.faces[fid[hit]]
    if smooth:
        n = np.einsum("ij,ijk->ik", bary, mesh.vertex_normals()[tri])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    else:
        n = mesh.face_normals()[fid[hit]]
    n = np.where((n @ -d)[:, None] > 0, -n, n)  # two-sided
    light = np.clip(n @ d, 0, 1) * 0.75 + 0.25 * np.clip(n @ look_at(d, 0 * d, up)[1], 0, 1) + 0.1
    if mode == "auto":
        mode = "color" if (mesh.vertex_colors is not None or (mesh.uv is not None and mesh.texture is not None)
                            or face_colors is not None) else "shaded"
    base = np.broadcast_to(np.asarray(color, np.float64), (hit.sum(), 3)).copy()
    if mode == "color":
        if face_colors is not None:
            base = np.asarray(face_colors, np.float64)[fid[hit]]
        elif mesh.uv is not None and mesh.texture is not None:
            uv = np.einsum("ij,ijk->ik", bary, mesh.uv[tri])
            known = np.isfinite(uv).all(axis=1)  # NaN uv: an unbound vertex, drawn in the plain colour
            base[known] = _sample_texture(mesh.texture, uv[known])
        elif mesh.vertex_colors is not None:
            base = np.einsum("ij,ijk->ik", bary, mesh.vertex_colors[tri])
        light = 0.55 + 0.45 * np.clip(light, 0, 1)
    img[hit] = np.clip(base * light[:, None], 0, 1)
    img = (img.reshape(h, w, 3) * 255).astype(np.uint8)

    if points is not None:
        names = list(points) if isinstance(points, dict) else None
        P = np.array([points[k] for k in names]) if names else np.asarray(points, np.float64).reshape(-1, 3)
        rel = P - c
        px = (rel @ R[0]) / scale + w / 2 - 0.5
        py = h / 2 - 0.5 - (rel @ R[1]) / scale
        depth = 10 * ext - rel @ d  # distance along the ray from the image plane
        tmap = np.where(hit, t, np.inf).reshape(h, w)
        colors = point_colors if point_colors is not None else [(220, 30, 30)] * len(P)
        bgr = np.ascontiguousarray(img[..., ::-1])
        for i in range(len(P)):
            xi, yi = int(round(px[i])), int(round(py[i]))
            if not (0 <= xi < w and 0 <= yi < h):
                continue
            visible = depth[i] <= tmap[yi, xi] + 0.02 * ext
            col = tuple(int(v) for v in colors[i][::-1])
            cv2.circle(bgr, (xi, yi), 3 if visible else 2, col if visible else (160, 160, 160), -1, cv2.LINE_AA)
            if labels and names and visible:
                cv2.putText(bgr, names[i], (xi + 3, yi - 3), cv2.FONT_HERSHEY_PLAIN, 0.7, (40, 40, 40), 1, cv2.LINE_AA)
        img = bgr[..., ::-1].copy()
    return img


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an RGB uint8 image as PNG (atomically)."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    if not cv2.imwrite(str(tmp), np.ascontiguousarray(image[..., ::-1])):
        raise OSError(f"could not write {path}")
    tmp.replace(path)
    return path


def montage(images: list[np.ndarray], columns: int | None = None, titles: list[str] | None = None) -> np.ndarray:
    """Tile equally sized RGB images into one, with optional titles."""
    import cv2

    columns = columns or len(images)
    h, w = images[0].shape[:2]
    rows = (len(images) + columns - 1) // columns
    out = np.full((rows * h, columns * w, 3), 255, np.uint8)
    for i, im in enumerate(images):
        r, cidx = divmod(i, columns)
        tile = np.ascontiguousarray(im)
        if titles:
            tile = tile.copy()
            cv2.putText(tile, titles[i], (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
        out[r * h:(r + 1) * h, cidx * w:(cidx + 1) * w] = tile
    return out
