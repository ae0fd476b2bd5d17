"""The database folder's layout: the one place that spells its folder and file names.

    DB/catalog.sqlite        scans and per-stage results (pipeline/catalog.py)
    DB/scans/<id>/           the scans (make-db writes scan.obj + its colour image)
    DB/truth/<id>/           simulated ground truth (make-db only; never read by a fit)
    DB/fits/<id>/            `facefit register`: fit.ply, landmarks.json, report.json, fit.npz
    DB/model/                `facefit build-model`: the shape model
    DB/textures/<id>/        `facefit texture` over a database: the textured heads
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

CATALOG_FILE = "catalog.sqlite"


@dataclass(frozen=True)
class DatabaseLayout:
    """Paths inside a database folder `root`."""

    root: Path

    def __init__(self, root: str | os.PathLike):
        object.__setattr__(self, "root", Path(root))

    @property
    def catalog(self) -> Path:
        return self.root / CATALOG_FILE

    @property
    def scans(self) -> Path:
        return self.root / "scans"

    @property
    def truth(self) -> Path:
        return self.root / "truth"

    @property
    def fits(self) -> Path:
        return self.root / "fits"

    @property
    def model(self) -> Path:
        return self.root / "model"

    @property
    def textures(self) -> Path:
        return self.root / "textures"

    def scan_dir(self, scan_id: str) -> Path:
        return self.scans / scan_id

    def truth_dir(self, scan_id: str) -> Path:
        return self.truth / scan_id

    def fit_dir(self, scan_id: str) -> Path:
        return self.fits / scan_id

    def texture_dir(self, scan_id: str) -> Path:
        return self.textures / scan_id

    def is_database(self) -> bool:
        return self.catalog.is_file()


def scan_named_in_report(fit_dir: str | os.PathLike, report: dict) -> Path | None:
    """The scan file a fit's report.json names (report["scan"]["path"]), tried as given, inside the fit
    folder and beside it (a relative path was relative to where `facefit fit` ran); None when it names
    none or none of those is a file."""
    path = (report.get("scan") or {}).get("path")
    if not path:
        return None
    fit_dir = Path(fit_dir)
    return next((p for p in (Path(path), fit_dir / path, fit_dir.parent / path) if p.is_file()), None)
