"""The studio's state, independent of any window: the shape model, the start head (the average or a
person), the texture, the current request {measurement: value} and the head it gives. The window
(studio.gui) only calls these methods and draws `vertices`; tests drive the same class without a display.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FacefitError

PARAMS_FORMAT = "facefit-studio-params"


@dataclass(frozen=True)
class HeadTexture:
    """The texture a studio head is drawn and saved with: materials (texture.export.Material: a skin
    material on the cylindrical uv, and ear materials when the source has ear textures) and where it came from."""

    materials: tuple
    source: str


@dataclass(frozen=True)
class SliderSpec:
    """One slider: the measurement's name, feature (region), readable label with its unit, unit, and
    the database range [lo, hi] (the slider's range)."""

    name: str
    feature: str
    label: str
    unit: str
    lo: float
    hi: float


def unit_label(unit: str) -> str:
    """The unit as a slider label shows it."""
    return {"deg": "°", "mm": "mm", "ratio": "ratio"}.get(unit, unit)


def load_head_texture(source: str, tc) -> HeadTexture:
    """The materials of --texture SOURCE: a `facefit texture`/`process` output folder (its head.obj's
    materials, so the ears and eyes keep their own textures), mean:DB, a folder of textured heads (their
    mean) or a folder holding a head_texture.png (synthesize_cmd.texture_source: the cylindrical texture
    and the eye textures; the cylinder covers the ears too).
    tc: the [texture] section (texture.config.TextureConfig: the cylinder's layout, the eye charts)."""
    from ..generic import load_generic_head
    from ..model.synthesize_cmd import texture_source
    from ..texture.export import SKIN, TEXTURE_FILE, Material, read_textured_obj
    from ..texture.head import head_images_materials

    head = load_generic_head()
    p = Path(source)
    if not source.startswith("mean:") and (p / "head.obj").is_file() and (p / TEXTURE_FILE).is_file():
        th = read_textured_obj(p / "head.obj")
        if th.faces.shape == head.faces.shape and np.array_equal(th.faces, head.faces) and th.face_material.min() >= 0:
            mats = []
            for k, name in enumerate(th.materials):
                faces = np.flatnonzero(th.face_material == k)
                if name not in th.images or len(faces) == 0:
                    continue
                mats.append(Material(name, th.images[name], faces, th.face_uv[faces],
                                     TEXTURE_FILE if name == SKIN else f"{name}.png"))
            covered = np.zeros(len(head.faces), bool)
            for m in mats:
                covered[m.faces] = True
            if mats and covered.all():
                return HeadTexture(tuple(mats), str(p))
        # another face order or a material without its image: the cylindrical and eye textures
    return HeadTexture(tuple(head_images_materials(texture_source(source), len(head.faces), tc)), source)


def grey_texture(colour, size: int, tc) -> HeadTexture:
    """A plain texture in `colour` (RGB in [0, 1]) on the cylindrical uv (tc: TextureConfig, its layout):
    an untextured head's OBJ/GLB."""
    from ..generic import load_generic_head
    from ..texture.export import head_materials
    from ..texture.fill import texture_layout

    img = np.empty((size, size, 3), np.uint8)
    img[:] = np.round(np.asarray(colour, np.float64)[:3] * 255).astype(np.uint8)
    layout = texture_layout(tc)
    return HeadTexture(tuple(head_materials(len(load_generic_head().faces), layout.face_uv, img, None)), "grey")


@dataclass(frozen=True)
class ParamsSettings:
    """What a params file asks of the studio: requests {name: value} (its values that differ from the
    start's, as synthesize --params), uncontrolled (the names of features the model has no region for,
    left as they are), correlated and refine (a studio file's flags; None where the file has none)."""

    requests: dict
    uncontrolled: tuple
    correlated: bool | None
    refine: bool | None


def read_params_settings(path: str | os.PathLike, model, start_values: np.ndarray,
                         skip=()) -> ParamsSettings:
    """The settings of a params file (any file `synthesize --params` reads, or one save_params wrote)
    for model (shape_model.ShapeModel) and a start whose measurements are start_values (m,); the names
    in skip (those a --set gives) are left out. FacefitError on a bad file or an unknown name."""
    from ..model.synthesize_cmd import params_requests, read_params

    params = read_params(str(path))
    doc = json.loads(Path(path).read_text())
    requests, uncontrolled = params_requests(model, {n: v for n, v in params.items() if n not in skip}, start_values)
    flags = {k: doc[k] if isinstance(doc, dict) and isinstance(doc.get(k), bool) else None
             for k in ("correlated", "refine")}
    return ParamsSettings(requests, tuple(uncontrolled), flags["correlated"], flags["refine"])


class StudioState:
    """What the studio shows and edits.

    model: shape_model.ShapeModel; start: model.heads.Head or None (the average head); texture:
    HeadTexture or None; refine False: the paper's RBF alone (synthesize --no-refine: faster, the
    requests met only roughly). `requests` {name: value in the measurement's unit} is the current request;
    `vertices` (n, 3) mm, model frame, the head it gives; `values` (m,) every measurement of that head
    in the catalogue's order (model.names). Every change calls apply(), which synthesises the head
    again from the start (model.synthesize: RBF + refinement, as `facefit synthesize`)."""

    def __init__(self, model, start=None, texture: HeadTexture | None = None, correlated: bool = False,
                 refine: bool = True):
        self.model = model
        self.texture = texture
        self.correlated = bool(correlated)
        self.refine = bool(refine)
        self.requests: dict[str, float] = {}
        self.synthesis = None
        self.last_seconds = 0.0
        self.sliders = self._slider_specs()
        model._gains()  # the refinement's geometry, built once here rather than in the first slider move (0.3 s)
        self._set_start(start)

    # -- what the panel shows ----------------------------------------------------------------------
    def _slider_specs(self) -> tuple[SliderSpec, ...]:
        m = self.model
        out = []
        for reg in m.regions.values():
            for j in reg.rows:
                meas = m.catalog[j]
                out.append(SliderSpec(meas.name, meas.feature, f"{meas.label} ({unit_label(meas.unit)})", meas.unit,
                                      float(m.measurement_min[j]), float(m.measurement_max[j])))
        return tuple(out)

    @property
    def regions(self) -> tuple[str, ...]:
        return tuple(self.model.regions)

    def sliders_of(self, region: str) -> tuple[SliderSpec, ...]:
        return tuple(s for s in self.sliders if s.feature == region)

    def value(self, name: str) -> float:
        """The current head's measurement `name` in its unit."""
        return float(self.values[self.model.index(name)])

    @property
    def start_vertices(self) -> np.ndarray:
        """(n, 3) mm, model frame: the head the edits start from."""
        return self.model.mean_head if self.start is None else self.start_model

    @property
    def start_label(self) -> str:
        return "average head" if self.start is None else Path(self.start.source).name

    # -- changes -------------------------------------------------------------------------------------
    def _set_start(self, start) -> None:
        self.start = start
        self.start_model = None if start is None else start.model_vertices
        self.start_values = self.model.measure(self.start_vertices)
        self.apply()

    def set_start(self, start) -> None:
        """Start from another head (heads.Head, or None: the average); the requests are dropped (they
        were values for the previous start)."""
        self.requests = {}
        self._set_start(start)

    def set(self, name: str, value: float, preview: bool = False) -> None:
        """Request measurement `name` = value (its unit; checked against the database range) and apply;
        preview: with the paper's RBF alone (under a millisecond, the request met roughly), until apply()."""
        self.model.check_request({name: float(value)})
        self.requests[name] = float(value)
        self.apply(preview)

    def set_many(self, values: dict[str, float]) -> None:
        """Replace the whole request by values {name: value} (checked) and apply."""
        self.requests = dict(self.model.check_request({n: float(v) for n, v in values.items()}))
        self.apply()

    def set_correlated(self, on: bool) -> None:
        """Unset measurements follow the set ones as the database covariance predicts (synthesize --correlated)."""
        self.correlated = bool(on)
        self.apply()

    def set_refine(self, on: bool) -> None:
        """The refinement on (requests met exactly) or off (the paper's RBF alone: synthesize --no-refine)."""
        self.refine = bool(on)
        self.apply()

    def reset(self, region: str | None = None) -> None:
        """Drop every request (region None) or those of one region, and apply."""
        if region is None:
            self.requests = {}
        else:
            if region not in self.model.regions:
                raise FacefitError(f"unknown region '{region}': the model has {', '.join(self.model.regions)}")
            names = {self.model.names[j] for j in self.model.regions[region].rows}
            self.requests = {n: v for n, v in self.requests.items() if n not in names}
        self.apply()

    def apply(self, preview: bool = False) -> None:
        """Synthesise the head of the current request from the start (vertices, values, synthesis); preview:
        without the refinement whatever `refine` says (`exact` tells which the current head is)."""
        t0 = time.perf_counter()
        refine = self.refine and not preview
        syn = self.model.synthesize(self.requests, self.start_model, refine=None if refine else False,
                                    correlated=self.correlated)
        self.exact = refine or not self.refine
        self.synthesis = syn
        self.vertices = syn.vertices
        self.values = np.array([syn.achieved[n] for n in self.model.names])
        self.last_seconds = time.perf_counter() - t0

    # -- the head in the start's own frame and units (what is saved) ----------------------------------
    def own_vertices(self) -> tuple[np.ndarray, str]:
        """((n, 3) mm in the start's own frame, its units): as `facefit synthesize` writes the head."""
        if self.start is None:
            return self.vertices, "mm"
        return self.start.own_displaced(self.vertices - self.synthesis.start), self.start.units

    # -- files -----------------------------------------------------------------------------------------
    def params_document(self) -> dict:
        """The slider settings as JSON: `facefit synthesize --params` reads its "requested"."""
        return {"format": PARAMS_FORMAT, "units": {"length": "mm", "angle": "deg"},
                "requested": {n: round(v, 6) for n, v in self.requests.items()}, "correlated": self.correlated,
                "refine": self.refine,
                "start": None if self.start is None else str(self.start.source)}

    def save_params(self, path: str | os.PathLike) -> Path:
        """Write the slider settings (params_document) to path, atomically."""
        from ..pipeline.cache import atomic_write_json

        path = Path(path)
        check_file_target(path, "params file")
        return atomic_write_json(path, self.params_document())

    def load_params(self, path: str | os.PathLike) -> dict[str, float]:
        """Read slider settings (a file save_params wrote, or anything `synthesize --params` reads: {name:
        value}, a `measure` output, a measurements.json): its values that differ from the start's become
        the request (as synthesize --params); a studio file also sets "correlated" and "refine". Returns the request."""
        got = read_params_settings(path, self.model, self.start_values)
        requests = self.model.check_request(got.requests)
        if got.correlated is not None:
            self.correlated = got.correlated
        if got.refine is not None:
            self.refine = got.refine
        self.set_many(requests)
        return requests

    def save_head(self, out: str | os.PathLike, grey=None) -> Path:
        """Write the current head into the folder out, whole (atomic_dir), as `facefit synthesize --texture`
        does: head.ply, landmarks.json, measurements.json, head.obj/head.mtl/PNGs, head.glb,
        head_colours.ply (textured with the studio's texture, else with `grey`, a HeadTexture)."""
        from ..generic import load_generic_head
        from ..io import write_mesh
        from ..io.units import UNIT_SCALE_MM
        from ..mesh import Mesh
        from ..model.heads import landmark_positions
        from ..pipeline.cache import atomic_dir, atomic_write_json, check_writable_folder
        from ..texture.export import write_textured_head

        out = check_writable_folder(out, "studio save", marker="measurements.json", make=False)
        if not self.exact:
            self.apply()  # a slider's preview head is not what is saved
        texture = self.texture or grey
        V, units = self.own_vertices()
        faces = load_generic_head().faces
        syn = self.synthesis
        k = 1.0 / UNIT_SCALE_MM[units]
        with atomic_dir(out) as tmp:
            write_mesh(tmp / "head.ply", Mesh(V, faces), units=units)
            lm = {n: [c * k for c in p] for n, p in landmark_positions(V).items()}
            atomic_write_json(tmp / "landmarks.json", {"units": units, "landmarks": lm})
            atomic_write_json(tmp / "measurements.json", {
                "units": {"length": "mm", "angle": "deg"}, "requested": dict(self.requests),
                "achieved": syn.achieved, "targets": syn.requested, "correlated": self.correlated, "refine": self.refine,
                "start": None if self.start is None else str(self.start.source)})
            if texture is not None:
                write_textured_head(tmp, V, faces, list(texture.materials), units)
        return out


def check_file_target(path: Path, what: str) -> None:
    """A file path that may be written: not a folder, in a writable existing folder."""
    if path.is_dir():
        raise FacefitError(f"{what} {path} is a folder: give a file path")
    parent = path.resolve().parent
    if not parent.is_dir():
        raise FacefitError(f"{what}: the folder {parent} does not exist: create it first")
    if not os.access(parent, os.W_OK):
        raise FacefitError(f"{what}: cannot write into {parent}: choose a writable location")
