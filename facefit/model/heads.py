"""Reading the heads the model works on: a database's or a folder's fits, one fit, or a mesh in the
generic topology; and writing a synthesised head as `fit` writes its outputs."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FacefitError

FIT_FILES = ("fit.ply", "landmarks.json", "report.json", "fit.npz")


@dataclass(frozen=True)
class Head:
    """A head in the generic topology. own (n, 3) mm in its own frame (the scan's, for a fit);
    to_model (4, 4) the rigid transform (rotation + translation) onto the generic head, the model's
    frame; units of its files; source: the path read."""

    own: np.ndarray
    to_model: np.ndarray
    units: str
    source: str

    @property
    def model_vertices(self) -> np.ndarray:
        """(n, 3) mm in the model frame."""
        from ..mesh import apply_transform

        return apply_transform(self.to_model, self.own)

    def own_displaced(self, displacement: np.ndarray) -> np.ndarray:
        """(n, 3) mm own-frame vertices moved by a model-frame displacement (n, 3): rows with zero
        displacement come back bit-identical."""
        return self.own + displacement @ self.to_model[:3, :3]


def check_topology(faces: np.ndarray | None, n_vertices: int, what: str, head=None) -> None:
    """FacefitError unless a mesh with n_vertices and faces (m, 3) (None: vertices only) is in the generic topology."""
    from ..generic import load_generic_head

    head = head or load_generic_head()
    if n_vertices != head.n_vertices or (faces is not None and (faces.shape != head.faces.shape
                                                                 or not np.array_equal(faces, head.faces))):
        raise FacefitError(f"{what} is not in the generic head's topology ({n_vertices} vertices, "
                           f"{0 if faces is None else len(faces)} faces; the generic head has {head.n_vertices} and "
                           f"{len(head.faces)}): give a `facefit fit` output or a mesh of this generic head")


def read_head(path: str | os.PathLike, units: str = "auto") -> Head:
    """A `facefit fit` output folder, a `facefit synthesize` output folder (its head.ply), or a PLY/OBJ
    mesh in the generic topology in `units` ("auto": the units the file declares, as facefit writes
    them, else detected from the head's size; a given unit is checked against the head's size)."""
    from ..generic import load_generic_head
    from ..mesh import procrustes  # the rigid transform onto the generic head, as the fits' head_frame_vertices

    path = Path(path)
    head = load_generic_head()
    if path.is_dir():
        if not (path / "fit.npz").is_file():
            if (path / "model.json").is_file():
                raise FacefitError(f"{path} is a shape model folder, not a head: give a `facefit fit` output folder "
                                   "or a mesh in the generic topology")
            if (path / "head.ply").is_file() and (path / "landmarks.json").is_file():
                # a `facefit synthesize` output: its head, in the units its landmarks.json records
                return read_head(path / "head.ply", _declared_units(path / "landmarks.json"))
            raise FacefitError(f"{path} holds no fit.npz (nor a synthesized head.ply): give a `facefit fit` output "
                               "folder or a mesh in the generic topology")
        from ..register.fit import FitResult

        fit = FitResult.load(path)
        check_topology(fit.faces, len(fit.vertices), f"fit {path}", head)
        if not np.isfinite(fit.vertices).all():
            raise FacefitError(f"fit {path} has NaN or infinite vertices: fit that scan again")
        T = procrustes(fit.vertices, head.vertices)
        # the fit's units as its landmarks.json records them (FitResult.save writes the same units into
        # fit.npz and landmarks.json), as for a synthesised head: fit.npz is opened once, by FitResult.load
        return Head(fit.vertices, T, _declared_units(path / "landmarks.json"), str(path))
    if not path.exists():
        raise FacefitError(f"{path} not found: give a `facefit fit` output folder or a PLY/OBJ mesh")
    if path.suffix.lower() not in (".ply", ".obj"):
        raise FacefitError(f"{path}: give a PLY or OBJ mesh in the generic topology, or a fit folder")
    from ..io import read_scan

    mesh, info = read_scan(path, units=units, texture=False, allow_nonfinite=True)
    check_topology(None if mesh.faces is None or len(mesh.faces) == 0 else mesh.faces, mesh.n_vertices, str(path), head)
    if not np.isfinite(mesh.vertices).all():
        raise FacefitError(f"{path} has NaN or infinite vertices: fix the mesh")
    T = procrustes(mesh.vertices, head.vertices)
    return Head(mesh.vertices, T, info["units"], str(path))


def _declared_units(landmarks_json: Path) -> str:
    """The "units" a landmarks.json written by fit/synthesize records (mm when it says none)."""
    import json

    from ..io.units import UNIT_SCALE_MM

    try:
        units = json.loads(landmarks_json.read_text()).get("units", "mm")
    except (OSError, ValueError, AttributeError):
        raise FacefitError(f"{landmarks_json} is not valid JSON: write the folder again") from None
    if units not in UNIT_SCALE_MM:
        raise FacefitError(f"{landmarks_json} gives units {units!r}: expected one of {', '.join(UNIT_SCALE_MM)}")
    return units


def find_fit_folders(root: str | os.PathLike) -> list[Path]:
    """The fit folders of a database (DB/fits/<id>/) or of any folder whose subfolders hold fits."""
    from ..pipeline.layout import DatabaseLayout

    root = Path(root)
    if not root.is_dir():
        raise FacefitError(f"{root} is not a folder: give a database after `facefit register` or a folder of fits")
    layout = DatabaseLayout(root)
    base = layout.fits if layout.fits.is_dir() else root
    folders = sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith("."))
    fits = [p for p in folders if (p / "fit.npz").is_file()]
    if not fits:
        raise FacefitError(f"{base} holds no fits (subfolders with fit.npz): run `facefit register` first")
    return fits


def confidence_of(report: dict) -> float | None:
    conf = report.get("confidence")
    if isinstance(conf, dict):
        return conf.get("value")
    return None if conf is None else float(conf)


def load_fits(root: str | os.PathLike, min_confidence: float, progress: bool = True):
    """(heads (M, n, 3) mm in the model frame, ids [M], excluded [{"id", "reason"}]) of every fit under root.
    A fit missing files or in another topology is an error; one of low confidence is left out."""
    import json

    from ..generic import load_generic_head

    head = load_generic_head()
    fingerprint = head.fingerprint()  # a hash of the whole generic head: once, not per fit
    folders = find_fit_folders(root)
    heads, ids, excluded = [], [], []
    try:
        from tqdm import tqdm

        it = tqdm(folders, desc="build-model: reading fits", unit="fit", disable=not progress, leave=False)
    except ImportError:  # pragma: no cover
        it = folders
    for p in it:
        missing = [f for f in FIT_FILES if not (p / f).is_file()]
        if missing:
            raise FacefitError(f"fit {p} lacks {', '.join(missing)}: fit that scan again or remove the folder")
        with np.load(p / "fit.npz", allow_pickle=False) as z:
            faces, hfv = z["faces"], z["head_frame_vertices"]
        check_topology(faces, len(hfv), f"fit {p}", head)
        try:
            report = json.loads((p / "report.json").read_text())
        except ValueError as exc:
            raise FacefitError(f"{p / 'report.json'} is not valid JSON ({exc}): fit that scan again") from None
        made_on = report.get("generic_head")
        if made_on is not None and made_on != fingerprint:
            raise FacefitError(f"fit {p} was made on another generic head ({made_on}, this facefit's is "
                               f"{fingerprint}): fit that scan again with this facefit, or remove it")
        c = confidence_of(report)
        if c is not None and c < min_confidence:
            reasons = "; ".join((report.get("confidence") or {}).get("reasons", []) or [])
            excluded.append({"id": p.name, "reason": f"confidence {c:.2f} < {min_confidence}" + (f" ({reasons})" if reasons else "")})
            continue
        if not np.isfinite(hfv).all():
            excluded.append({"id": p.name, "reason": "NaN vertices"})
            continue
        heads.append(np.asarray(hfv, np.float64))
        ids.append(p.name)
    return (np.stack(heads) if heads else np.zeros((0, head.n_vertices, 3))), ids, excluded


def landmark_positions(vertices: np.ndarray) -> dict[str, list]:
    """{name: [x, y, z]} of the generic head's 38 Farkas landmarks on vertices (n, 3): the names `facefit
    fit` writes in its landmarks.json (each the landmark's vertex, as a fit's are)."""
    from ..generic import load_generic_head

    return {n: vertices[i].tolist() for n, i in load_generic_head().points("landmarks").items()}
