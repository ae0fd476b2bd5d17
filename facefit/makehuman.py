"""Readers for the MakeHuman assets: the base mesh (hm08) and sparse morph targets.

Coordinates are returned in millimetres: x to the subject's left, y up, z forward (MakeHuman's frame).
"""
from __future__ import annotations

import gzip
import json
from functools import lru_cache

import numpy as np

from .assets import asset_path, facefit_home
from .config import load_config, section
from .errors import FacefitError
from .head_config import AssetsConfig


def _mm() -> float:
    return section(load_config(), "assets", AssetsConfig).makehuman_unit_mm


@lru_cache(maxsize=1)
def load_base_mesh() -> dict:
    """The hm08 base mesh.

    Returns dict with
      vertices (19158, 3) float mm; quads (q, 4) int; quad_uv (q, 4) int indices into uv;
      uv (t, 2) float; quad_group (q,) int index into group_names; group_names list[str].
    Parsed once and cached as .npz in $FACEFIT_HOME.
    """
    src = asset_path("3dobjs/base.obj")
    cache = facefit_home() / "cache" / "base_mesh.npz"
    if cache.is_file() and cache.stat().st_mtime >= src.stat().st_mtime:
        z = np.load(cache, allow_pickle=False)
        d = {k: z[k] for k in z.files}
        d["group_names"] = [str(s) for s in d["group_names"]]
        d["vertices"] = d["vertices_units"] * _mm()
        return d
    verts, uvs, quads, quad_uv, quad_group, groups = [], [], [], [], [], []
    current = -1
    with open(src) as fh:
        for line in fh:
            tag = line[:2]
            if tag == "v ":
                verts.append(line.split()[1:4])
            elif tag == "vt":
                uvs.append(line.split()[1:3])
            elif tag == "g ":
                groups.append(line.split()[1])
                current = len(groups) - 1
            elif tag == "f ":
                corners = [c.split("/") for c in line.split()[1:]]
                if len(corners) == 3:  # hm08 is all quads; keep triangles as degenerate quads
                    corners.append(corners[2])
                quads.append([int(c[0]) - 1 for c in corners])
                quad_uv.append([int(c[1]) - 1 if len(c) > 1 and c[1] else -1 for c in corners])
                quad_group.append(current)
    d = {
        "vertices_units": np.array(verts, np.float64),
        "uv": np.array(uvs, np.float64),
        "quads": np.array(quads, np.int64),
        "quad_uv": np.array(quad_uv, np.int64),
        "quad_group": np.array(quad_group, np.int64),
        "group_names": np.array(groups),
    }
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_suffix(".tmp.npz")
    np.savez(tmp, **d)
    tmp.replace(cache)
    d["group_names"] = list(groups)
    d["vertices"] = d["vertices_units"] * _mm()
    return d


def group_quads(name: str) -> np.ndarray:
    """(k, 4) quads of one OBJ group of the base mesh (e.g. 'body', 'helper-l-eye')."""
    base = load_base_mesh()
    gid = base["group_names"].index(name)
    return base["quads"][base["quad_group"] == gid]


@lru_cache(maxsize=4096)
def load_target(rel: str) -> tuple[np.ndarray, np.ndarray]:
    """A sparse morph target, e.g. 'nose/nose-scale-vert-incr'.

    Returns (indices (k,) int, deltas (k, 3) float mm) over the base mesh's vertices.
    """
    if not rel.endswith(".target.gz"):
        rel = rel + ".target.gz"
    path = asset_path(f"targets/{rel}")
    with gzip.open(path, "rt") as fh:
        rows = [ln.split() for ln in fh if ln.strip() and not ln.startswith("#")]
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    arr = np.array(rows, np.float64)
    return arr[:, 0].astype(np.int64), arr[:, 1:4] * _mm()


def list_targets(folder: str) -> list[str]:
    """Target names (without .target.gz) in one targets/ sub-folder, sorted."""
    root = asset_path("targets") / folder
    return sorted(str(p.relative_to(asset_path("targets")))[: -len(".target.gz")] for p in root.glob("*.target.gz"))


@lru_cache(maxsize=1)
def mirror_map() -> np.ndarray:
    """(19158,) index of each base vertex's mirror partner (itself on the midline)."""
    path = asset_path("mesh_metadata/hm08.mirror")
    arr = np.loadtxt(path, dtype=str)
    n = len(load_base_mesh()["vertices"])
    out = np.arange(n)
    out[arr[:, 0].astype(np.int64)] = arr[:, 1].astype(np.int64)
    return out


@lru_cache(maxsize=1)
def vertex_groups() -> dict:
    """MakeHuman's named vertex groups as {name: (k,) int array}."""
    raw = json.loads(asset_path("mesh_metadata/basemesh_vertex_groups.json").read_text())
    return {k: np.concatenate([np.arange(a, b + 1) for a, b in v]) for k, v in raw.items()}


def texture_mask(name: str) -> np.ndarray:
    """A greyscale UV mask from textures/ ('face', 'lips', 'ears', 'eyelids') as (h, w) float in [0, 1]."""
    import cv2

    img = cv2.imread(str(asset_path(f"textures/mpfb_{name}.jpg")), cv2.IMREAD_GRAYSCALE)
    return img.astype(np.float64) / 255.0


TARGET_HALVES = ("all", "a", "b")


@lru_cache(maxsize=1)
def _slider_of_target() -> dict[str, str]:
    """{target name: its slider} from MakeHuman's target.json: the targets one slider drives (its two
    directions, both sides) belong together, so a split never puts half a slider on each side."""
    meta = json.loads(asset_path("targets/target.json").read_text())
    out = {}
    for folder, entry in meta.items():
        for cat in entry.get("categories", []):
            for t in cat.get("targets", []):
                out[f"{folder}/{t}"] = f"{folder}/{cat['name']}"
    return out


def split_targets(names, half: str, seed: int = 0) -> tuple[str, ...]:
    """The targets of one of two disjoint halves ("a" or "b"; "all" keeps every name) of `names`:
    within each folder (a region: nose, mouth, ...) its sliders are shuffled by `seed` and dealt
    alternately to a and b. Targets of no slider (macrodetails' race/gender/age blends) are split
    the same way, each its own group. A benchmark builds the shape prior from one half and
    simulates its population from the other, so that the prior has not seen the test faces.

    The deal runs over every slider of the folder on disk (target files and target.json), not over
    the names passed: the prior and the population list different targets of one folder (the prior
    every file, the population its adult sliders), and a deal over each list's own sliders would
    give halves that overlap."""
    if half not in TARGET_HALVES:
        raise FacefitError(f"unknown target half '{half}': expected one of {', '.join(TARGET_HALVES)}")
    names = tuple(names)
    if half == "all":
        return names
    slider = _slider_of_target()
    keep = set()
    for folder in sorted({n.split("/", 1)[0] for n in names}):
        keys = sorted(_folder_groups(folder) | {slider.get(n, n) for n in names if n.split("/", 1)[0] == folder})
        order = np.random.default_rng([seed, sum(map(ord, folder))]).permutation(len(keys))
        keep |= {keys[i] for j, i in enumerate(order) if (j % 2 == 0) == (half == "a")}
    return tuple(n for n in names if slider.get(n, n) in keep)


@lru_cache(maxsize=None)
def _folder_groups(folder: str) -> frozenset:
    """The split's groups of one target folder: the sliders of target.json and of its target files."""
    slider = _slider_of_target()
    files = list_targets(folder) if (asset_path("targets") / folder).is_dir() else []
    return frozenset({slider.get(t, t) for t in files} | {s for t, s in slider.items() if t.split("/", 1)[0] == folder})
