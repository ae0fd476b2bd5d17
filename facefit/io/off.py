"""OFF: a text writer (vertex colours, the units comment) with the fast formatter; read by Open3D."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import __version__
from ..config import load_config, section
from ..mesh import Mesh
from ..pipeline.cache import atomic_write_text
from .config import IoConfig
from .text import coordinate_decimals, format_rows


def write_off(path: Path, mesh: Mesh, units: str) -> list[Path]:
    """ASCII OFF at full precision (Open3D writes 6 significant digits); colours as COFF."""
    cd = coordinate_decimals(units, section(load_config(), "io", IoConfig).coordinate_decimals_mm)
    if mesh.vertex_colors is not None:
        head = "COFF"
        c = np.clip(np.rint(mesh.vertex_colors * 255.0), 0, 255)
        rows = np.hstack([mesh.vertices, c, np.full((len(c), 1), 255.0)])
        row = " ".join([f"%.{cd}f"] * 3 + ["%d"] * 4) + "\n"
        body = (row * len(rows)) % tuple(rows.ravel().tolist())
    else:
        head = "OFF"
        body = format_rows("", mesh.vertices, f"%.{cd}f")
    text = f"{head}\n# facefit {__version__}\n# units: {units}\n{mesh.n_vertices} {len(mesh.faces)} 0\n"
    atomic_write_text(path, text + body + format_rows("3 ", mesh.faces, "%d"))
    return [path]
