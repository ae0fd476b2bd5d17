"""Named landmark files: facefit JSON, MeshLab PickedPoints (.pp), CSV.

Coordinates are stored and returned exactly as given (shortest float repr, so a round trip is
bit-exact); `units` is the label that travels with them. Convert with `landmarks_to_mm`.

JSON: {"units": "mm", "landmarks": {"prn": [x, y, z], ...}, "groups": {"landmarks": [names], ...}}
      ("groups" optional: the simulated truth files list landmarks and feature points together, and a
      feature point may sit on a landmark's vertex; coincidence is an error only within a group)
.pp:  MeshLab XML, <point x= y= z= name= active="1"/>; units in <DocumentData><Units name=.../>
CSV:  optional first line "# units: mm", then a header name,x,y,z and one row per landmark.
"""
from __future__ import annotations

import csv
import io
import json
import os
import xml.etree.ElementTree as ET
from datetime import datetime
from pathlib import Path

import numpy as np

from ..config import load_config, section
from ..errors import FacefitError
from ..pipeline.cache import atomic_write_text
from .config import IoConfig
from .units import UNIT_SCALE_MM

LANDMARK_FORMATS = (".json", ".pp", ".csv")


def read_landmarks(path: str | os.PathLike, units: str | None = None) -> tuple[dict[str, np.ndarray], str | None]:
    """Read a landmark file.

    Returns ({name: (3,) float}, units) with coordinates as stored; units is the file's label
    ("mm" | "cm" | "m"), else `units` if given, else None (the file does not say).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if not path.is_file():
        raise FacefitError(f"landmark file {path} not found: give an existing .json, .pp or .csv file")
    if ext not in LANDMARK_FORMATS:
        raise FacefitError(f"landmark file {path}: unknown extension {ext!r}; use .json, .pp or .csv")
    text = path.read_text(encoding="utf-8", errors="replace")
    if not text.strip():
        raise FacefitError(f"landmark file {path} is empty: give a file with named points")
    reader = {".json": _parse_json, ".pp": _parse_pp, ".csv": _parse_csv}[ext]
    pairs, file_units, groups = reader(text, path)
    if file_units is not None and file_units not in UNIT_SCALE_MM:
        raise FacefitError(f"landmark file {path} has unknown units {file_units!r}: use mm, cm or m")
    if units is not None and units not in UNIT_SCALE_MM:
        raise FacefitError(f"units {units!r} are not known: use mm, cm or m")
    landmarks = _to_dict(pairs, str(path))
    check_landmarks(landmarks, str(path), groups)
    return landmarks, file_units or units


def read_landmark_groups(path: str | os.PathLike) -> dict[str, list[str]]:
    """The "groups" of a JSON landmark file ({} when it has none or is not JSON)."""
    path = Path(path)
    if path.suffix.lower() != ".json":
        return {}
    return _parse_json(path.read_text(encoding="utf-8", errors="replace"), path)[2] or {}


def write_landmarks(path: str | os.PathLike, landmarks: dict, units: str = "mm",
                    groups: dict[str, list[str]] | None = None) -> Path:
    """Write {name: (3,)} landmarks (coordinates as given, labelled `units`) atomically, format by extension.

    groups: optional {group: [names]} (stored in JSON only); coincident points are allowed across groups."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in LANDMARK_FORMATS:
        raise FacefitError(f"cannot write landmarks to {path}: unknown extension {ext!r}; use .json, .pp or .csv")
    if units not in UNIT_SCALE_MM:
        raise FacefitError(f"units {units!r} are not known: use mm, cm or m")
    if not isinstance(landmarks, dict) or not landmarks:
        raise FacefitError(f"no landmarks to write to {path}: give a non-empty {{name: [x, y, z]}} dict")
    lm = {str(k): _point(v, str(k), str(path)) for k, v in landmarks.items()}
    check_landmarks(lm, str(path), groups)
    text = {".json": _format_json, ".pp": _format_pp, ".csv": _format_csv}[ext](lm, units)
    if groups and ext == ".json":
        doc = json.loads(text)
        doc["groups"] = {str(g): [str(n) for n in names] for g, names in groups.items()}
        text = json.dumps(doc, indent=1) + "\n"
    atomic_write_text(path, text)
    return path


def check_landmarks(landmarks: dict[str, np.ndarray], where: str = "landmarks",
                    groups: dict[str, list[str]] | None = None) -> None:
    """NaN/inf coordinates and coincident landmarks are errors (the RBF system would be singular).

    groups: {group: [names]}; coincidence is checked within each group (and among the names in no group)."""
    if groups:
        grouped = {n for names in groups.values() for n in names}
        sets = [[n for n in names if n in landmarks] for names in groups.values()]
        sets.append([n for n in landmarks if n not in grouped])
        for names in sets:
            if names:
                check_landmarks({n: landmarks[n] for n in names}, where)
        return
    names = list(landmarks)
    if not names:
        raise FacefitError(f"{where} holds no landmarks: give at least one named point")
    P = np.array([landmarks[n] for n in names], np.float64).reshape(-1, 3)
    bad = ~np.isfinite(P).all(axis=1)
    if bad.any():
        which = [names[i] for i in np.flatnonzero(bad)[:5]]
        raise FacefitError(f"{where}: landmark(s) {', '.join(which)} have NaN or infinite coordinates: fix or remove them")
    if len(P) > 1:
        from scipy.spatial import cKDTree

        tol = section(load_config(), "io", IoConfig).landmark_same_position_tol
        pairs = sorted(cKDTree(P).query_pairs(max(tol, 0.0) + 1e-300))
        if pairs:
            i, j = pairs[0]
            raise FacefitError(
                f"{where}: landmarks {names[i]} and {names[j]} are at the same position {P[i].tolist()}: "
                "a singular RBF system follows; move or remove one"
            )


def landmarks_to_mm(landmarks: dict[str, np.ndarray], units: str | None) -> dict[str, np.ndarray]:
    """The landmarks scaled from `units` to millimetres (None: error, the units must be known)."""
    if units not in UNIT_SCALE_MM:
        raise FacefitError(f"landmark units {units!r} are not known: pass --units mm|cm|m")
    s = UNIT_SCALE_MM[units]
    return {k: np.asarray(v, np.float64) * s for k, v in landmarks.items()}


def landmarks_from_picks(
    vertices: np.ndarray, picked: list[int] | np.ndarray, names: list[str], init: dict | None = None
) -> dict[str, np.ndarray]:
    """Named landmarks from picked vertex indices (in the order of `names`).

    vertices (n, 3) float; picked (k,) int vertex indices, k <= len(names); names the landmark
    names asked for in order; init {name: (3,)} gives the names not picked (k < len(names)).
    Returns {name: (3,) float}, the picked points snapped to the vertices.
    """
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    picked = np.asarray(picked, np.int64).ravel()
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise FacefitError(f"landmark names {', '.join(dup)} are asked for twice: give each name once")
    if len(picked) > len(names):
        raise FacefitError(f"{len(picked)} points picked for {len(names)} names: pick one point per name")
    if len(picked) and (picked.min() < 0 or picked.max() >= len(vertices)):
        raise FacefitError(f"picked vertex index out of range (the scan has {len(vertices)} vertices)")
    out = {n: np.asarray(v, np.float64).copy() for n, v in (init or {}).items()}
    for name, idx in zip(names, picked):
        out[name] = vertices[idx].copy()
    missing = [n for n in names if n not in out]
    if missing:
        raise FacefitError(f"no point picked for {', '.join(missing[:6])}: pick them (shift+click) or pass --init")
    check_landmarks(out, "picked landmarks")
    return out


# ---------------------------------------------------------------------------------------------


def _point(value, name: str, where: str) -> np.ndarray:
    try:
        p = np.asarray(value, np.float64).reshape(3)
    except (ValueError, TypeError) as exc:
        raise FacefitError(f"{where}: landmark {name} is not three numbers ({value!r}): fix the file") from exc
    return p


def _to_dict(pairs: list[tuple[str, object]], where: str) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, value in pairs:
        name = str(name).strip()
        if not name:
            raise FacefitError(f"{where}: a landmark has no name: name every point")
        if name in out:
            raise FacefitError(f"{where}: landmark {name} appears twice: keep one")
        out[name] = _point(value, name, where)
    return out


def _parse_json(text: str, path: Path):
    try:
        doc = json.loads(text, object_pairs_hook=lambda kv: kv)  # keep duplicate keys visible
    except json.JSONDecodeError as exc:
        raise FacefitError(f"landmark file {path} is not valid JSON ({exc}): fix the file") from exc
    if not isinstance(doc, list):
        raise FacefitError(f"landmark file {path}: expected {{\"units\": ..., \"landmarks\": {{name: [x, y, z]}}}}")
    top = dict(doc)
    if "landmarks" in top:
        body = top["landmarks"]
        units = top.get("units")
    else:  # a bare {name: [x, y, z]} mapping
        body, units = doc, None
    if not isinstance(body, list):
        raise FacefitError(f"landmark file {path}: 'landmarks' must map names to [x, y, z]")
    keys = [k for k, _ in doc]
    if len(set(keys)) != len(keys):
        raise FacefitError(f"landmark file {path}: a top-level key appears twice: fix the file")
    groups = top.get("groups") if "landmarks" in top else None
    if groups is not None:
        if not isinstance(groups, list) or not all(isinstance(v, list) for _, v in groups):
            raise FacefitError(f"landmark file {path}: 'groups' must map group names to lists of landmark names")
        groups = {str(k): [str(n) for n in v] for k, v in groups}
    return body, units, groups


def _parse_pp(text: str, path: Path):
    try:
        root = ET.fromstring(text.replace("<!DOCTYPE PickedPoints>", ""))
    except ET.ParseError as exc:
        raise FacefitError(f"landmark file {path} is not valid PickedPoints XML ({exc}): fix the file") from exc
    if root.tag != "PickedPoints":
        raise FacefitError(f"landmark file {path}: root element is <{root.tag}>, expected <PickedPoints>")
    units = None
    u = root.find("DocumentData/Units")
    if u is not None:
        units = u.get("name")
    pairs = []
    for p in root.iter("point"):
        if p.get("active", "1") in ("0", "false"):
            continue  # MeshLab: a template point not placed
        try:
            xyz = [float(p.get(k)) for k in ("x", "y", "z")]
        except (TypeError, ValueError) as exc:
            raise FacefitError(f"landmark file {path}: point {p.get('name')!r} lacks numeric x, y, z") from exc
        pairs.append((p.get("name", ""), xyz))
    if not pairs:
        raise FacefitError(f"landmark file {path} has no active <point> elements: pick some points")
    return pairs, units, None


def _parse_csv(text: str, path: Path):
    lines = text.splitlines()
    units = None
    body = []
    for line in lines:
        s = line.strip()
        if s.startswith("#"):
            key, _, val = s[1:].partition(":")
            if key.strip().lower() == "units":
                units = val.strip()
            continue
        if s:
            body.append(line)
    rows = list(csv.reader(body))
    if not rows or [c.strip().lower() for c in rows[0][:4]] != ["name", "x", "y", "z"]:
        raise FacefitError(f"landmark file {path}: CSV needs a header line name,x,y,z")
    pairs = []
    for k, row in enumerate(rows[1:], start=2):
        if len(row) < 4:
            raise FacefitError(f"landmark file {path}: row {k} has {len(row)} fields, expected name,x,y,z")
        try:
            pairs.append((row[0], [float(c) for c in row[1:4]]))
        except ValueError as exc:
            raise FacefitError(f"landmark file {path}: row {k} ({','.join(row)}) has a non-number: fix it") from exc
    if not pairs:
        raise FacefitError(f"landmark file {path} has a header but no landmarks")
    return pairs, units, None


def _format_json(lm: dict, units: str) -> str:
    doc = {"units": units, "landmarks": {k: [float(c) for c in v] for k, v in lm.items()}}
    return json.dumps(doc, indent=1) + "\n"


def _format_pp(lm: dict, units: str) -> str:
    now = datetime.now()
    out = [
        "<!DOCTYPE PickedPoints>",
        "<PickedPoints>",
        " <DocumentData>",
        f'  <DateTime time="{now:%H:%M:%S}" date="{now:%Y-%m-%d}"/>',
        '  <User name="facefit"/>',
        f'  <Units name="{units}"/>',
        " </DocumentData>",
    ]
    for name, p in lm.items():
        q = ET.Element("point", {"x": repr(float(p[0])), "y": repr(float(p[1])), "z": repr(float(p[2])),
                                 "name": name, "active": "1"})
        out.append(" " + ET.tostring(q, encoding="unicode"))
    out.append("</PickedPoints>")
    return "\n".join(out) + "\n"


def _format_csv(lm: dict, units: str) -> str:
    buf = io.StringIO()
    buf.write(f"# units: {units}\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["name", "x", "y", "z"])
    for name, p in lm.items():
        w.writerow([name] + [repr(float(c)) for c in p])
    return buf.getvalue()
