"""Texture images: read as RGB uint8, encode as PNG (OpenCV)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FacefitError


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


def encode_png(image: np.ndarray) -> bytes:
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise FacefitError(f"texture must be (h, w, 3) uint8 RGB, got {img.dtype} {img.shape}: convert it first")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))
    if not ok:
        raise FacefitError("could not encode the texture as PNG")
    return buf.tobytes()
