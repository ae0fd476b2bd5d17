"""The mean full-head texture of a database (the texture of the average head the shape model
synthesises, paper Fig. 17). Every texture shares the generic head's cylindrical parameterisation,
so the mean is texel by texel; texels a scan saw weigh more than filled ones (texture_seen.png).
The eye textures (eye_l.png, eye_r.png: texture/eyes.py) share the generic head's eye charts, so their
mean is texel by texel too, over the heads that have one (a scan that did not show an eye has none)."""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import FacefitError

SEEN_FILE = "texture_seen.png"  # 255 seen in the scan, 128 filled, 0 under no face
EYE_SIDES = ("l", "r")


@dataclass(frozen=True)
class HeadImages:
    """The images any head in the generic topology is textured with (texture.head.texture_for_head):
    skin (h, w, 3) uint8 on the cylinder; eyes {side "l" / "r": (h, w, 3) uint8} on the generic head's
    eye charts (texture.eyes.eye_charts; a side left out stays in the cylinder)."""

    skin: np.ndarray
    eyes: dict = field(default_factory=dict)


def eye_file(side: str) -> str:
    """The file name of an eye texture (the eye_<side> material's PNG, export.head_materials)."""
    return f"eye_{side}.png"


def seen_mask_image(seen: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """(h, w, 3) uint8 grey image of the seen (h, w) and covered (h, w) masks (255 / 128 / 0)."""
    m = np.where(seen, 255, np.where(covered, 128, 0)).astype(np.uint8)
    return np.repeat(m[..., None], 3, axis=2)


def mean_texture(images: list[np.ndarray], weights: list[np.ndarray] | None = None) -> np.ndarray:
    """(h, w, 3) uint8 weighted mean of cylindrical textures (each (h, w, 3) uint8, one size);
    weights: per texture (h, w) float >= 0 (default equal). Texels no texture weighs take the plain mean."""
    if not images:
        raise FacefitError("no textures to average: give at least one textured head")
    shape = images[0].shape
    if any(im.shape != shape for im in images):
        raise FacefitError(f"the textures differ in size ({sorted({im.shape for im in images})}): make them with one "
                           "[texture] width/height")
    acc = np.zeros(shape, np.float64)
    wsum = np.zeros(shape[:2], np.float64)
    plain = np.zeros(shape, np.float64)
    for k, im in enumerate(images):
        w = np.ones(shape[:2]) if weights is None else np.asarray(weights[k], np.float64)
        acc += w[..., None] * im
        wsum += w
        plain += im
    out = np.where(wsum[..., None] > 0, acc / np.maximum(wsum, 1e-12)[..., None], plain / len(images))
    return (out + 0.5).clip(0, 255).astype(np.uint8)


def mean_texture_of(folders: list[str | os.PathLike], filled_weight: float = 0.2) -> np.ndarray:
    """The mean texture of textured heads' folders (each with head_texture.png, written by `facefit
    texture` or `process`; texture_seen.png, when there, weighs seen texels 1 and filled ones filled_weight)."""
    from ..io.images import read_image_rgb
    from .export import TEXTURE_FILE

    images, weights = [], []
    for f in folders:
        f = Path(f)
        if not (f / TEXTURE_FILE).is_file():
            raise FacefitError(f"{f} has no {TEXTURE_FILE}: run `facefit texture` or `facefit process` there first")
        images.append(read_image_rgb(f / TEXTURE_FILE))
        if (f / SEEN_FILE).is_file():
            m = read_image_rgb(f / SEEN_FILE)[..., 0]
            weights.append(np.where(m >= 192, 1.0, filled_weight))
        else:
            weights.append(np.ones(images[-1].shape[:2]))
    return mean_texture(images, weights)


def mean_eye_textures(folders: list[str | os.PathLike]) -> dict[str, np.ndarray]:
    """{side: (h, w, 3) uint8} the mean eye textures of textured heads' folders, each side over the
    folders that have its eye_<side>.png (all one size: made with one [texture] eye_chart_px_per_mm);
    a side none has is left out. Their texels the scan did not see were filled from the nearest seen
    one (eyes.py) and weigh the same."""
    from ..io.images import read_image_rgb

    out = {}
    for side in EYE_SIDES:
        images = [read_image_rgb(Path(f) / eye_file(side)) for f in folders if (Path(f) / eye_file(side)).is_file()]
        if images:
            out[side] = mean_texture(images)
    return out


def mean_head_images(folders: list[str | os.PathLike], filled_weight: float = 0.2) -> HeadImages:
    """The mean texture and mean eye textures of textured heads' folders (mean_texture_of,
    mean_eye_textures); of one folder, its own images as they are."""
    return HeadImages(mean_texture_of(folders, filled_weight), mean_eye_textures(folders))


def database_mean_images(db: str | os.PathLike, filled_weight: float = 0.2) -> HeadImages:
    """The mean texture and mean eye textures of a database's textured heads (DB/textures/<id>/,
    pipeline.layout)."""
    from ..pipeline.layout import DatabaseLayout

    folders = sorted(p for p in DatabaseLayout(db).textures.glob("*") if p.is_dir())
    if not folders:
        raise FacefitError(f"{db} has no textured heads under textures/: texture its fits first")
    return mean_head_images(folders, filled_weight)
