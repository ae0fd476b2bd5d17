"""The texture stage as one call: checks, binding, filling and the ears of a fitted head
(`texture_fit`), its files (`save_textured_head`), and the texture of a synthesised head (`texture_for_head`:
the skin and eye images of a person or a database's mean, `head_images_materials`).
"""
from __future__ import annotations

import os
import shutil
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import FacefitError
from ..mesh import Mesh


def texture_config(cfg: dict | None = None):
    """The [texture] section (TextureConfig) of a configuration dict (default: load_config())."""
    from ..config import load_config, section
    from .config import TextureConfig

    return section(cfg if cfg is not None else load_config(), "texture", TextureConfig)


# --------------------------------------------------------------------------------------------
# input checks (before any work)


def check_fit_uv(uv: np.ndarray) -> None:
    """A fit without any scan texture coordinates cannot be textured from its scan."""
    if uv is None or not np.isfinite(np.asarray(uv, np.float64)).all(1).any():
        raise FacefitError("the fit has no texture coordinates (its scan had none, or nothing was bound): "
                           "fit a scan that has uv and a colour image")


def check_scan_image(scan: Mesh, scan_path, cfg, warn=print) -> np.ndarray | None:
    """The scan's colour image (h, w, 3) uint8, checked against its texture coordinates; None (a grey
    texture follows) when it has none and [texture] missing_image = "grey", else an error."""
    if scan.uv is None:
        raise FacefitError(f"{scan_path} has no texture coordinates: give a scan with uv into its colour image")
    uv = scan.uv[np.isfinite(scan.uv).all(1)]
    if len(uv) == 0:
        raise FacefitError(f"{scan_path} has no finite texture coordinates: re-export the scan with its uv")
    lo, hi = uv.min(0), uv.max(0)
    if lo.min() < -0.01 or hi.max() > 1.01:
        raise FacefitError(f"{scan_path}'s texture coordinates run over [{lo.min():.3g}, {hi.max():.3g}], not [0, 1] "
                           "(pixel units?): re-export them normalised to the image")
    if scan.texture is None:
        if cfg.missing_image == "grey":
            warn(f"warning: {scan_path} has no colour image: the texture is plain grey ([texture] missing_image)")
            return None
        raise FacefitError(f"{scan_path} has no colour image (no material with map_Kd beside it): give the scan with "
                           "its image, or set [texture] missing_image = \"grey\"")
    img = np.asarray(scan.texture)
    if img.ndim != 3 or img.shape[2] < 3 or min(img.shape[:2]) < 2:
        raise FacefitError(f"{scan_path}'s colour image is {img.shape}: give an RGB image")
    grid = uv_grid_size(uv)
    if grid is not None and grid != (img.shape[1], img.shape[0]):
        raise FacefitError(f"{scan_path}'s texture coordinates address a {grid[0]} x {grid[1]} pixel grid but its colour "
                           f"image is {img.shape[1]} x {img.shape[0]}: give the image the scan was made with")
    return img


def uv_grid_size(uv: np.ndarray) -> tuple[int, int] | None:
    """(columns, rows) when the texture coordinates (k, 2) sit on the pixel centres of a regular grid
    (a range scanner's image: u = (i + 0.5) / columns, v likewise), else None (photographs' uv)."""
    out = []
    for j in (0, 1):
        x = np.unique(np.round(uv[:, j], 7))
        x = x[(x > 0) & (x < 1)]
        if len(x) < 8 or len(x) > 0.2 * len(uv):
            return None
        n = int(round(1.0 / np.median(np.diff(x))))
        # on the grid: every value is (i + 0.5) / n
        off = np.abs((x * n - 0.5) - np.round(x * n - 0.5))
        if n < 2 or np.quantile(off, 0.95) > 0.02:
            return None
        out.append(n)
    return out[0], out[1]


def check_scan_matches_fit(fit, scan: Mesh, scan_path) -> None:
    """The fit's texture coordinates point into the scan it was made from: refuse another scan."""
    n = fit.report.get("scan_vertices")
    if n is not None and int(n) != scan.n_vertices:
        raise FacefitError(f"{scan_path} has {scan.n_vertices} vertices but the fit was made from a scan with {n}: "
                           "give the scan the fit was made from")


def check_out_dir(out) -> Path:
    """The output folder: absent (made when the texture is done, staged_output) or a folder (its
    other files kept); the nearest existing folder above it must be writable."""
    from ..pipeline.cache import check_writable_folder

    return check_writable_folder(out, "--out", make=False)


@contextmanager
def staged_output(out: Path):
    """A temporary folder beside out whose files move into out (made if absent) when the body
    succeeds; when it fails, nothing of it reaches out."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.parent / f".{out.name}.tmp.{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir()
    try:
        yield stage
        out.mkdir(parents=True, exist_ok=True)
        for f in sorted(stage.iterdir()):
            os.replace(f, out / f.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# the stage


@dataclass
class TexturedHead:
    """A textured fit: texture (fill.CylindricalTexture), ears [EarTexture], materials [export.Material],
    report, eyes [eyes.EyeTexture]."""

    texture: object
    ears: list
    materials: list
    report: dict = field(default_factory=dict)
    eyes: list = field(default_factory=list)


def warm_opencv_lab():
    """A started thread that makes OpenCV build its Lab conversion tables (0.06-0.11 s at a process's
    first conversion to Lab, which the ear step makes): OpenCV releases the GIL while it works, so on
    a second core this overlaps the texture step. Join it before the ears' first conversion."""
    import threading

    import cv2

    def build() -> None:
        cv2.cvtColor(np.zeros((1, 1, 3), np.float32), cv2.COLOR_RGB2Lab)

    thread = threading.Thread(target=build, name="facefit-opencv-lab", daemon=True)
    thread.start()
    return thread


def _ear_step(fit, scan: Mesh, image: np.ndarray, cfg: dict, points, report: dict, warm=None) -> list:
    """The ears' textures (facefit.texture.ears, Eq. 16-19), their report in report["ears"].
    warm: the warm_opencv_lab thread, joined here (inside the ears' time: any wait is theirs)."""
    from . import ears as ears_mod

    t0 = time.perf_counter()
    if warm is not None:
        warm.join()
    out = ears_mod.ear_textures(fit, scan, image, ears_mod.ear_config(cfg), points)
    report["ears"] = {"done": True, "sides": [e.side for e in out], "seconds": round(time.perf_counter() - t0, 4),
                      "reports": {e.side: e.report for e in out}}
    return out


def _eye_step(fit, lookup, tc, report: dict) -> list:
    """The eyes' own textures (facefit.texture.eyes), their report in report["eyes"]."""
    from ..generic import load_generic_head
    from .eyes import eye_textures

    t0 = time.perf_counter()
    forward = load_generic_head().head_frame(fit.vertices)[2, :3]  # the head frame's z in the scan's frame
    out = eye_textures(fit.vertices, fit.faces, lookup, tc, forward)
    report["eyes"] = {"sides": [e.side for e in out], "seconds": round(time.perf_counter() - t0, 4),
                      "reports": {e.side: e.report for e in out}}
    return out


def bind_fit(fit, lookup, image: np.ndarray, tc):
    """The binding (binding.Binding) of a fit to its scan's colour image, the bound vertices' uv read
    again through the scan's own triangles (lookup, fill.ScanLookup, with its corner uv): the fit
    keeps one uv per scan vertex, wrong on a seam between two photographs."""
    from ..mesh import vertex_normals
    from .binding import bind_to_image

    uv = np.asarray(fit.uv, np.float64).copy()
    ok = np.flatnonzero(np.asarray(fit.bound, bool) & np.isfinite(uv).all(1))
    vuv, vd = lookup.uv_at(fit.vertices[ok], vertex_normals(fit.vertices, fit.faces)[ok], tc.lookup_max_mm)
    near = vd <= tc.lookup_max_mm
    uv[ok[near]] = vuv[near]
    return bind_to_image(fit.vertices, fit.faces, uv, fit.bound, image, tc)


def grey_texture(fit, cfg) -> "object":
    """A plain grey cylindrical texture for a scan without a colour image (missing_image = "grey")."""
    from .fill import CylindricalTexture, texture_layout

    layout = texture_layout(cfg)
    H, W = layout.height, layout.width
    img = np.full((H, W, 3), int(round(cfg.grey * 255)), np.uint8)
    no = np.zeros((H, W), bool)
    return CylindricalTexture(img, layout.face_uv, no, no, layout.covered.reshape(H, W), np.full(len(fit.faces), 3),
                              np.full((len(fit.vertices), 3), cfg.grey), None, {"grey": True})


def texture_fit(fit, scan: Mesh, image: np.ndarray | None, cfg: dict | None = None, ear_points: dict | None = None,
                ears: bool = True, corner_uv: np.ndarray | None = None) -> TexturedHead:
    """The full-head texture and the ear textures of a fit (register.fit.FitResult) made from scan
    (its Mesh with per-vertex uv, mm) with colour image (h, w, 3) uint8 (None: grey, no ears).
    ear_points: given ear feature points in pixels ({"ear_l_sa": (x, y), ...}, ears.read_ear_points).
    corner_uv (m, 3, 2): the scan's uv per face corner where it has seams (read_scan's info["corner_uv"])."""
    from ..config import load_config
    from .export import head_materials
    from .fill import ScanLookup, fill_texture

    cfg = cfg if cfg is not None else load_config()
    tc = texture_config(cfg)
    check_fit_uv(fit.uv)
    report: dict = {}
    t0 = time.perf_counter()
    warm = warm_opencv_lab() if (ears and image is not None) else None
    if image is None:
        tex = grey_texture(fit, tc)
        report["texture"] = tex.report
    else:
        t1 = time.perf_counter()
        lookup = ScanLookup.build(scan, image, corner_uv)
        binding = bind_fit(fit, lookup, image, tc)
        t_bind = time.perf_counter() - t1
        tex = fill_texture(fit.vertices, fit.faces, binding, lookup, tc)
        report["texture"] = tex.report
        report["texture"]["seconds"]["binding"] = round(t_bind, 4)
    report["seconds"] = {"texture": round(time.perf_counter() - t0, 4)}
    ear_list = _ear_step(fit, scan, image, cfg, ear_points, report, warm) if (ears and image is not None) else []
    if image is None:
        report["ears"] = {"done": False, "reason": "no colour image"}
    eye_list = _eye_step(fit, lookup, tc, report) if (image is not None and tc.eye_chart) else []
    mats = head_materials(len(fit.faces), tex.face_uv, tex.image, ear_list + eye_list)
    return TexturedHead(tex, ear_list, mats, report, eye_list)


def save_textured_head(out_dir, fit, result: TexturedHead, units: str = "mm") -> list[Path]:
    """head.obj/.mtl/PNGs, head.glb, head_colours.ply, texture_seen.png (255 seen, 128 filled) and
    texture.json (the report) into out_dir."""
    from ..pipeline.cache import atomic_write_bytes, atomic_write_json
    from .export import encode_png, write_textured_head
    from .mean import SEEN_FILE, seen_mask_image

    written = write_textured_head(out_dir, fit.vertices, fit.faces, result.materials, units)
    tex = result.texture
    written.append(atomic_write_bytes(Path(out_dir) / SEEN_FILE, encode_png(seen_mask_image(tex.seen, tex.covered))))
    written.append(atomic_write_json(Path(out_dir) / "texture.json", result.report))
    return written


def head_images_materials(images, n_faces: int, tc) -> list:
    """The materials (export.Material) of a head in the generic topology (n_faces faces) textured with
    images (mean.HeadImages, or an (h, w, 3) uint8 cylindrical image alone): the skin on the cylinder's
    uv, the eyes on their charts (eyes.eye_textures_of_images; none with tc.eye_chart off). tc: TextureConfig."""
    from .export import head_materials
    from .eyes import eye_textures_of_images
    from .fill import texture_layout
    from .mean import HeadImages

    images = images if isinstance(images, HeadImages) else HeadImages(images)
    img = np.asarray(images.skin)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise FacefitError(f"the texture must be an (h, w, 3) uint8 RGB image, got {img.dtype} {img.shape}")
    eyes = eye_textures_of_images(images.eyes, tc.eye_chart_px_per_mm) if tc.eye_chart else []
    return head_materials(n_faces, texture_layout(tc).face_uv, img, eyes)


def texture_for_head(vertices: np.ndarray, images, out_dir=None, units: str = "mm",
                     faces: np.ndarray | None = None, tc=None) -> list:
    """A synthesised head's texture (`facefit synthesize ... --texture`): any head in the generic
    topology (vertices (n, 3) mm) takes the images of a textured head (mean.HeadImages: the start
    person's head_texture.png and eye textures, or a database's mean ones, mean.py; or a cylindrical
    (h, w, 3) uint8 image alone) as they are, since every head shares the generic head's cylindrical uv
    and eye charts. tc: TextureConfig (default: the configuration's). Returns the materials
    (export.Material); with out_dir, also writes head.obj/.mtl/head_texture.png (eye_l.png, eye_r.png),
    head.glb and head_colours.ply there."""
    from ..generic import load_generic_head
    from .export import write_textured_head

    head = load_generic_head()
    faces = head.faces if faces is None else np.asarray(faces, np.int64)
    V = np.asarray(vertices, np.float64)
    if V.shape != head.vertices.shape:
        raise FacefitError(f"a head in the generic topology has {head.n_vertices} vertices, got {V.shape}")
    mats = head_images_materials(images, len(faces), tc if tc is not None else texture_config())
    if out_dir is not None:
        write_textured_head(out_dir, V, faces, mats, units)
    return mats


def stderr(msg: str) -> None:
    print(msg, file=sys.stderr)
