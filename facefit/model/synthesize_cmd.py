"""`facefit synthesize MODEL --out DIR [--start FIT] [--set NAME=VALUE ...] [--params FILE] [--normalised]`.

Writes DIR/head.ply (generic topology), DIR/landmarks.json (as `fit` writes it) and
DIR/measurements.json ({"units", "requested": the asked {name: value}, "achieved": every measurement,
"targets": every measurement's target}).
With --start the head is that person edited, in the start's own frame and units; else the average
head, in the model's (generic head's) frame, mm. With --texture SOURCE the head also gets
head.obj/head.mtl/head_texture.png/eye_l.png/eye_r.png/head.glb/head_colours.ply as `facefit texture`
writes them: the start person's cylindrical and eye textures (a texture/process output folder) or a
database's mean ones (`mean:DB`, a folder of textured heads such as DB/textures, or a folder holding a
mean head_texture.png and eye textures); every head shares the generic head's cylindrical uv and eye
charts, so either applies as it is.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from ..errors import FacefitError


def add_arguments(parser) -> None:
    parser.add_argument("model", metavar="MODEL", help="model folder from `facefit build-model` (or its model.json)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (written atomically)")
    parser.add_argument("--start", metavar="FIT", help="edit this person: a `facefit fit` output folder, a `facefit "
                        "synthesize` output folder, or a PLY/OBJ mesh in the generic topology (default: the average "
                        "head); the result is in the start's frame and units")
    parser.add_argument("--units", default="auto", choices=["auto", "mm", "cm", "m"], help="units of a mesh --start "
                        "(default auto: the units the file declares, else detected from the head's size)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="a measurement's requested value, in its unit (mm, deg; `facefit model-info MODEL` lists the names and "
                        "ranges); repeat for more")
    parser.add_argument("--params", metavar="FILE", help="JSON {name: value}, a `facefit measure` output or a "
                        "measurements.json of synthesize: its values that differ from the start's are the requests "
                        "(measurements of features the model has no region for are left out); --set wins")
    parser.add_argument("--normalised", action="store_true", help="values are in [0, 1] of the database range (0 its "
                        "minimum, 1 its maximum)")
    parser.add_argument("--no-refine", action="store_true", help="the paper's RBF alone (no refinement)")
    parser.add_argument("--texture", metavar="SOURCE", help="texture the head: a `facefit texture`/`process` output "
                        "folder (its head_texture.png and eye textures), mean:DB (the mean textures of DB/textures/*), or "
                        "a folder whose subfolders are textured heads (their mean)")
    parser.add_argument("--correlated", action="store_true", help="unset measurements follow the set ones as the "
                        "database's covariance predicts (else they keep the start's values)")


def read_params(params: str | None) -> dict[str, float]:
    """{name: value} of a --params FILE: a JSON object {name: value}, a `facefit measure` output (its
    "measurements") or a `facefit synthesize` measurements.json (its "requested"); FacefitError on a bad one."""
    out: dict[str, float] = {}
    if not params:
        return out
    p = Path(params)
    if not p.is_file():
        raise FacefitError(f"--params {p} not found: give a JSON file of {{name: value}}")
    try:
        doc = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise FacefitError(f"--params {p} is not valid JSON ({exc}): fix the file") from None
    for key in ("measurements", "requested"):
        if isinstance(doc, dict) and isinstance(doc.get(key), dict):
            doc = doc[key]
            break
    if not isinstance(doc, dict):
        raise FacefitError(f"--params {p} must hold a JSON object {{name: value}}")
    for k, v in doc.items():
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            shown = repr(v) if len(repr(v)) <= 40 else repr(v)[:37] + "..."
            raise FacefitError(f"--params {p}: {k} must be a number, got {shown}: give a JSON object {{name: value}}")
        out[str(k)] = float(v)
    return out


def parse_sets(sets: list[str]) -> dict[str, float]:
    """{name: value} of --set NAME=VALUE strings (FacefitError on a bad one)."""
    out: dict[str, float] = {}
    for s in sets:
        name, eq, value = s.partition("=")
        if not eq or not name.strip():
            raise FacefitError(f"--set {s!r}: write NAME=VALUE, e.g. --set nose.width=36")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise FacefitError(f"--set {s!r}: {value!r} is not a number") from None
    return out


# a --params value this close to the start's own (mm or deg; `measure` writes 4 decimals) is no request
PARAMS_SAME = 1e-3


def params_requests(model, params: dict[str, float], start_values: np.ndarray) -> tuple[dict[str, float], list[str]]:
    """The requests of a --params file: the values that differ from the start's own (start_values (m,),
    in units) by more than PARAMS_SAME, so that `measure` -> edit -> `synthesize` asks only what was
    edited; and the names left out because the model cannot control their feature (a whole `measure`
    output holds the ears' too). Unknown names are an error (model.index)."""
    out, uncontrolled = {}, []
    for name, v in params.items():
        j = model.index(name)
        if np.isfinite(v) and abs(v - start_values[j]) <= PARAMS_SAME:
            continue
        if model.catalog[j].feature not in model.regions:
            uncontrolled.append(name)
            continue
        out[name] = v
    return out, uncontrolled


def texture_source(source: str):
    """The images (texture.mean.HeadImages: the cylindrical texture and the eye textures) of --texture
    SOURCE (checked before any work): mean:DB (the database's mean ones), a folder with head_texture.png
    (its images as they are: head_texture.png, eye_l.png, eye_r.png), or a folder whose subfolders hold
    head_texture.png (their mean)."""
    from ..texture.export import TEXTURE_FILE
    from ..texture.mean import database_mean_images, mean_head_images

    if source.startswith("mean:"):
        db = Path(source[len("mean:"):])
        if not db.is_dir():
            raise FacefitError(f"--texture {source}: {db} is not a folder: give mean:DB with a textured database")
        return database_mean_images(db)
    p = Path(source)
    if not p.is_dir():
        raise FacefitError(f"--texture {source} is not a folder: give a `facefit texture`/`process` output folder or "
                           "mean:DB")
    if (p / TEXTURE_FILE).is_file():
        return mean_head_images([p])
    heads = sorted(q for q in p.iterdir() if q.is_dir() and (q / TEXTURE_FILE).is_file())
    if not heads:
        raise FacefitError(f"--texture {source} holds no {TEXTURE_FILE} (nor subfolders with one): give a `facefit "
                           "texture`/`process` output folder, a folder of them, or mean:DB")
    return mean_head_images(heads)


def write_synthesis(out: Path, vertices_mm, units: str, requested: dict, achieved: dict, texture=None,
                    targets: dict | None = None) -> None:
    """The output folder's files, written together (atomic_dir): head.ply, landmarks.json (as `fit` writes
    it: {"landmarks": {name: [x, y, z]}, "units"}), measurements.json ({"units", "requested": the asked
    {name: value}, "achieved": every measurement, "targets": every measurement's target}); with texture
    (texture.mean.HeadImages, or an (h, w, 3) uint8 cylindrical image alone) also the textured head's
    files (texture.head.texture_for_head)."""
    from ..generic import load_generic_head
    from ..io import write_mesh
    from ..io.units import UNIT_SCALE_MM
    from ..mesh import Mesh
    from ..pipeline.cache import atomic_dir, atomic_write_json
    from .heads import landmark_positions

    k = 1.0 / UNIT_SCALE_MM[units]
    with atomic_dir(out) as tmp:
        write_mesh(tmp / "head.ply", Mesh(vertices_mm, load_generic_head().faces), units=units)
        lm = {n: [c * k for c in p] for n, p in landmark_positions(vertices_mm).items()}
        atomic_write_json(tmp / "landmarks.json", {"units": units, "landmarks": lm})  # FitResult.save's form
        doc = {"units": {"length": "mm", "angle": "deg"}, "requested": requested, "achieved": achieved}
        if targets is not None:
            doc["targets"] = targets
        atomic_write_json(tmp / "measurements.json", doc)
        if texture is not None:
            from ..texture.head import texture_for_head

            texture_for_head(vertices_mm, texture, out_dir=tmp, units=units)


def synthesize_folder(model, out: Path, requests: dict[str, float], start_path=None, units: str = "auto", texture=None,
                      refine: bool | None = None, correlated: bool = False, start=None):
    """Synthesise a head from checked requests {name: value} with the model (shape_model.ShapeModel),
    from the person at start_path (a fit or synthesize folder, or a mesh in `units`; or start, a
    heads.Head already read; None: the average head), and write the folder out (write_synthesis;
    texture: texture.mean.HeadImages, an (h, w, 3) uint8 image or None). Returns the model's Synthesis."""
    from .heads import read_head

    if start is None and start_path:
        start = read_head(start_path, units)
    syn = model.synthesize(requests, None if start is None else start.model_vertices, refine=refine,
                           correlated=correlated)
    if start is None:
        vertices, out_units = syn.vertices, "mm"
    else:
        vertices, out_units = start.own_displaced(syn.vertices - syn.start), start.units
    asked = {n: syn.requested[n] for n in requests}
    write_synthesis(out, vertices, out_units, asked, syn.achieved, texture, targets=syn.requested)
    return syn


def run(args) -> int:
    from ..pipeline.cache import check_writable_folder
    from .heads import read_head
    from .shape_model import ShapeModel

    params, sets = read_params(args.params), parse_sets(args.set)
    out = check_writable_folder(args.out, "synthesize --out", marker="measurements.json", make=False)
    model = ShapeModel.load(args.model)
    start = read_head(args.start, args.units) if args.start else None
    margin = model.config["range_margin"]
    if args.normalised:
        for n, v in {**params, **sets}.items():
            if not np.isfinite(v):
                raise FacefitError(f"--normalised {n} = {v}: give a finite number in [0, 1]")
            if not -margin <= v <= 1 + margin:
                raise FacefitError(f"--normalised {n} = {v:g} is outside [0, 1] by more than {margin:g}: "
                                   "give a value in [0, 1] of the database range")
        params = {n: model.from_normalised(n, v) for n, v in params.items()}
        sets = {n: model.from_normalised(n, v) for n, v in sets.items()}
    if params:
        q0 = model.measure(model.mean_head if start is None else start.model_vertices)
        params, uncontrolled = params_requests(model, {n: v for n, v in params.items() if n not in sets}, q0)
        if uncontrolled:
            print(f"synthesize: --params: {len(uncontrolled)} measurements of features this model has no region for "
                  f"left as they are ({', '.join(uncontrolled[:3])}{', ...' if len(uncontrolled) > 3 else ''})",
                  file=sys.stderr)
    requests = model.check_request({**params, **sets})
    texture = texture_source(args.texture) if args.texture else None
    syn = synthesize_folder(model, out, requests, texture=texture, refine=False if args.no_refine else None,
                            correlated=args.correlated, start=start)
    worst = max((abs(syn.achieved[n] - syn.requested[n]) / model.measurement_range[model.index(n)] for n in requests),
                default=0.0)
    gave = [r for r, g in syn.gave_way.items() if g]
    others = [r for r in syn.moved if r not in syn.edited]
    print(f"{out}: edited {', '.join(syn.edited) or 'nothing'}" + (f" (kept by moving {', '.join(others)})" if others else "")
          + f"; requested measurements within {100 * worst:.2f}% of "
          f"their range; {syn.refine_iterations} refinement steps" + (f"; Mahalanobis bound gave way in {', '.join(gave)}"
                                                                      if gave else "") + f"; {1000 * syn.seconds:.1f} ms")
    if gave:
        print(f"synthesize: the request lies beyond the realistic shapes of {', '.join(gave)}: it was pulled back "
              "into the model's Mahalanobis bound", file=sys.stderr)
    return 0
