"""A simulated population of adult heads from MakeHuman's CC0 morph targets.

A subject is a JSON-able dict of parameters: macro sliders (gender, age, muscle, weight, a race mix),
signed local sliders (an incr/decr pair is one slider in [-1, 1]) and appearance (skin tone, cap
and hair colours). `subject_base_vertices(params)` turns it into the subject's (19158, 3) base-mesh
vertices in mm, rigidly aligned back onto the base head so every subject sits in the same place.
Sampling is deterministic per (seed, index): subject i does not depend on how many are drawn.
"""
from __future__ import annotations

import json
from functools import lru_cache

import numpy as np

from .. import makehuman as mh
from ..config import load_config
from ..errors import FacefitError
from ..mesh import procrustes
from .hair import hair_volume_params

RACES = ("african", "asian", "caucasian")


def _cfg(cfg: dict | None) -> dict:
    return cfg if cfg is not None else load_config()["synth"]


@lru_cache(maxsize=1)
def local_sliders(folders: tuple[str, ...], exclude: tuple[str, ...]) -> list[dict]:
    """The local sliders of MakeHuman's target.json for the given folders.

    Returns [{"name", "folder", "neg": [targets], "pos": [targets], "single": bool}]; a sided slider
    lists its left and right targets. Sliders whose name contains an `exclude` word are left out.
    """
    meta = json.loads(mh.asset_path("targets/target.json").read_text())
    out = []
    for folder in folders:
        if folder not in meta:
            raise FacefitError(f"target folder '{folder}' is not in MakeHuman's target.json: fix [synth] folders")
        for cat in meta[folder]["categories"]:
            name = cat["name"]
            if any(word in name for word in exclude):
                continue
            if "opposites" in cat:
                o = cat["opposites"]
                if cat.get("has_left_and_right"):
                    neg = [o["negative-left"], o["negative-right"]]
                    pos = [o["positive-left"], o["positive-right"]]
                else:
                    neg, pos = [o["negative-unsided"]], [o["positive-unsided"]]
                out.append({"name": name, "folder": folder, "neg": [f"{folder}/{t}" for t in neg if t],
                            "pos": [f"{folder}/{t}" for t in pos if t], "single": False})
            else:
                out.append({"name": name, "folder": folder, "neg": [],
                            "pos": [f"{folder}/{t}" for t in cat["targets"]], "single": True})
    return out


def _age_param(age_years: float, young_years: float, old_years: float) -> float:
    """MakeHuman's age slider in [0.5, 1] (young..old); adults younger than `young` use the young target."""
    return 0.5 + 0.5 * float(np.clip((age_years - young_years) / (old_years - young_years), 0.0, 1.0))


def sample_subject(index: int, seed: int = 0, cfg: dict | None = None) -> dict:
    """One subject's parameters, deterministic per (seed, index). See sample_subjects."""
    cfg = _cfg(cfg)
    rng = np.random.default_rng([int(seed), int(index), 7001])
    # ages: most subjects 18-60 (a clipped normal), a few older
    lo, hi = cfg["age_range_years"]
    age = float(np.clip(rng.normal(cfg["age_mean_years"], cfg["age_sd_years"]), lo, hi))
    # mostly clearly female or male, some in between
    sex = float(rng.random() < 0.5)
    gender = sex + (1.0 - 2.0 * sex) * min(abs(rng.normal(0.0, cfg["gender_sd"])), 0.5)
    race = rng.dirichlet(np.full(3, cfg["race_concentration"]))
    muscle = float(np.clip(rng.normal(0.5, cfg["muscle_sd"]), 0.0, 1.0))
    weight = float(np.clip(rng.normal(0.5, cfg["weight_sd"]), 0.0, 1.0))
    sliders = {}
    sd = cfg["slider_sd"]
    for s in local_sliders(tuple(cfg["folders"]), tuple(cfg["exclude"])):
        if s["single"]:
            # face-shape targets (oval, square ...): most subjects use a little of one or two
            v = float(rng.random() * cfg["shape_target_max"]) if rng.random() < cfg["shape_target_prob"] else 0.0
        else:
            # a slider's own standard deviation (by name) overrides its folder's
            v = float(np.clip(rng.normal(0.0, sd.get(s["name"], sd.get(s["folder"], sd["default"]))), -cfg["slider_max"],
                              cfg["slider_max"]))
        sliders[s["name"]] = round(v, 4) if _in_half(s, cfg) else 0.0
    # skin tone 0 (light) .. 1 (dark), loosely tied to the race mix
    tone = float(np.clip(0.85 * race[0] + 0.35 * race[1] + 0.08 * race[2] + rng.normal(0, 0.08), 0, 1))
    cap_colors = np.asarray(cfg["cap_colors"], np.float64)
    cap = cap_colors[rng.integers(len(cap_colors))] * rng.uniform(0.85, 1.1)
    return {
        "id": f"s{index:04d}",
        "index": int(index),
        "seed": int(seed),
        "gender": round(gender, 4),
        "age_years": round(age, 2),
        "age": round(_age_param(age, cfg["young_years"], cfg["old_years"]), 4),
        "muscle": round(muscle, 4),
        "weight": round(weight, 4),
        "race": {r: round(float(w), 4) for r, w in zip(RACES, race)},
        "sliders": sliders,
        "skin_tone": round(tone, 4),
        "cap_color": [round(float(c), 4) for c in np.clip(cap, 0, 1)],
        "hair_color": [round(float(c), 4) for c in rng.uniform(0.03, 0.12) * np.array([1.0, 0.85, 0.7])],
        "brow_darkness": round(float(rng.uniform(0.45, 0.85)), 4),
        # the bathing cap's lower edge: a plane cap_front_mm above the eyes at the front, tilting down backwards
        "cap_front_mm": round(float(rng.uniform(*cfg["cap_front_mm"])), 2),
        "cap_tilt_deg": round(float(rng.uniform(*cfg["cap_tilt_deg"])), 2),
        "hair_band_mm": round(float(rng.uniform(*cfg["hair_band_mm"])), 2),
        "iris_color": [round(float(c), 4) for c in rng.choice([[0.25, 0.15, 0.08], [0.3, 0.4, 0.55], [0.3, 0.35, 0.2]])],
        "albedo_seed": int(rng.integers(2**31)),
        "scan_seed": int(rng.integers(2**31)),
        "free_form": free_form_bumps(index, seed, cfg),
        **hair_volume_params(index, seed, cfg),  # {} without hair volume (its own stream)
    }


def free_form_bumps(index: int, seed: int, cfg: dict) -> list[list[float]]:
    """Smooth individual variation outside the span of MakeHuman's targets, so that a registration
    method that knows those targets does not meet its own model in the test data.

    Returns rows [cx, cy, cz, dx, dy, dz, sigma] (mm): Gaussian bumps centred on head vertices of
    the base mesh, displacing by d * exp(-|v - c|^2 / (2 sigma^2)). Own random stream: adding this
    changed no other parameter.
    """
    n = int(cfg["free_form_bumps"])
    if n <= 0:
        return []
    rng = np.random.default_rng([int(seed), int(index), 7002])
    head = _head_base_indices()
    centres = mh.load_base_mesh()["vertices"][rng.choice(head, n, replace=False)]
    disp = rng.normal(0.0, cfg["free_form_sd_mm"], (n, 3))
    sigma = rng.uniform(*cfg["free_form_sigma_mm"], n)
    amplitude = cfg["free_form_amplitude_mm"]
    if len(amplitude) == 2:
        # the field scaled to a drawn peak over the head (its own stream: the bumps stay the same)
        target = np.random.default_rng([int(seed), int(index), 7003]).uniform(*amplitude)
        peak = np.linalg.norm(apply_free_form_field(mh.load_base_mesh()["vertices"][head], centres, disp, sigma), axis=1).max()
        disp = disp * (target / max(peak, 1e-9))
    return np.round(np.column_stack([centres, disp, sigma]), 3).tolist()


def apply_free_form_field(vertices: np.ndarray, centres: np.ndarray, disp: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """(n, 3) displacement at vertices (n, 3) of Gaussian bumps at centres (k, 3) moving by disp (k, 3)
    with widths sigma (k,) mm."""
    d2 = ((vertices[:, None, :] - centres[None]) ** 2).sum(-1)
    return np.exp(-d2 / (2.0 * sigma ** 2)) @ disp


def apply_free_form(vertices: np.ndarray, bumps: list) -> np.ndarray:
    """vertices (n, 3) mm moved by the Gaussian bumps of free_form_bumps: (n, 3)."""
    if not bumps:
        return vertices
    b = np.asarray(bumps, np.float64)
    return vertices + apply_free_form_field(vertices, b[:, :3], b[:, 3:6], b[:, 6])


def sample_subjects(n: int, seed: int = 0, cfg: dict | None = None) -> list[dict]:
    """n subjects' parameter dicts (JSON-able), deterministic per (seed, index)."""
    if int(n) < 0:
        raise FacefitError(f"cannot sample {n} subjects: give n >= 0")
    return [sample_subject(i, seed, cfg) for i in range(int(n))]


def population_half(cfg: dict | None = None) -> frozenset | None:
    """The targets of [synth] targets_half (split by targets_split_seed, makehuman.split_targets), or
    None for "all": a population the shape prior (built from the other half) has not seen."""
    cfg = _cfg(cfg)
    half = cfg["targets_half"]
    if half == "all":
        return None
    return _half_names(population_target_names(cfg), half, int(cfg["targets_split_seed"]))


@lru_cache(maxsize=4)
def _half_names(names: tuple[str, ...], half: str, seed: int) -> frozenset:
    return frozenset(mh.split_targets(names, half, seed))


def _in_half(slider: dict, cfg: dict) -> bool:
    """Whether a local slider's targets belong to the population's half (a slider is never split)."""
    keep = population_half(cfg)
    return keep is None or all(t in keep for t in slider["neg"] + slider["pos"])


def half_macro_weights(weights: dict[str, float], cfg: dict | None = None) -> dict[str, float]:
    """macro_weights restricted to the population's half, the race blends and the universal ones each
    rescaled to their old sum (a subject stays one whole head when some of its blends are missing)."""
    keep = population_half(cfg)
    if keep is None:
        return weights
    out = {}
    for universal in (True, False):
        mine = {t: w for t, w in weights.items() if t.startswith("macrodetails/universal-") == universal}
        kept = {t: w for t, w in mine.items() if t in keep}
        total, left = sum(mine.values()), sum(kept.values())
        out.update({t: w * total / left for t, w in kept.items()} if left > 1e-9 else {})
    return out


def _pairs(x: float, lo: str, mid: str, hi: str) -> list[tuple[str, float]]:
    """MakeHuman's piecewise-linear blend of a slider x in [0, 1] over three target names."""
    if x < 0.5:
        return [(lo, 1 - 2 * x), (mid, 2 * x)]
    return [(mid, 2 - 2 * x), (hi, 2 * x - 1)]


def macro_weights(params: dict) -> dict[str, float]:
    """{macrodetails target: weight} for the subject's gender, age, muscle, weight and race mix.

    Race targets weigh race * gender * age; universal targets gender * age * muscle * weight
    (MakeHuman's macro modifier scheme; age between the young and old targets).
    """
    g = float(params["gender"])
    a = (float(params["age"]) - 0.5) * 2.0  # 0 young .. 1 old
    genders = [("female", 1 - g), ("male", g)]
    ages = [("young", 1 - a), ("old", a)]
    muscles = _pairs(float(params["muscle"]), "minmuscle", "averagemuscle", "maxmuscle")
    weights = _pairs(float(params["weight"]), "minweight", "averageweight", "maxweight")
    out: dict[str, float] = {}
    for race, wr in params["race"].items():
        for gn, wg in genders:
            for an, wa in ages:
                w = wr * wg * wa
                if w > 1e-6:
                    out[f"macrodetails/{race}-{gn}-{an}"] = w
    for gn, wg in genders:
        for an, wa in ages:
            for mn, wm in muscles:
                for wn, ww in weights:
                    w = wg * wa * wm * ww
                    if w > 1e-6:
                        out[f"macrodetails/universal-{gn}-{an}-{mn}-{wn}"] = w
    return out


def local_weights(params: dict, cfg: dict | None = None) -> dict[str, float]:
    """{local target: weight} from the subject's signed sliders (a negative value drives the decr target)."""
    cfg = _cfg(cfg)
    out: dict[str, float] = {}
    for s in local_sliders(tuple(cfg["folders"]), tuple(cfg["exclude"])):
        v = float(params["sliders"].get(s["name"], 0.0))
        names = s["pos"] if v > 0 or s["single"] else s["neg"]
        if abs(v) > 1e-6:
            for t in names:
                out[t] = out.get(t, 0.0) + abs(v)
    return out


def macro_target_names() -> tuple[str, ...]:
    """Every macrodetails target macro_weights can use (race-gender-age and universal ones)."""
    genders, ages = ("female", "male"), ("young", "old")
    names = [f"macrodetails/{r}-{g}-{a}" for r in RACES for g in genders for a in ages]
    names += [f"macrodetails/universal-{g}-{a}-{m}-{w}" for g in genders for a in ages
              for m in ("minmuscle", "averagemuscle", "maxmuscle") for w in ("minweight", "averageweight", "maxweight")]
    return tuple(names)


def population_target_names(cfg: dict | None = None) -> tuple[str, ...]:
    """Every target a sampled subject can use: the macro targets, then the local sliders' targets."""
    cfg = _cfg(cfg)
    local = sorted({t for s in local_sliders(tuple(cfg["folders"]), tuple(cfg["exclude"])) for t in s["neg"] + s["pos"]})
    return macro_target_names() + tuple(local)


def _stack_targets(names: tuple[str, ...], n_vertices: int):
    """(3 n_vertices, len(names)) CSR matrix: column j holds target j's deltas (mm), x y z interleaved."""
    from scipy.sparse import csr_matrix

    rows, cols, vals = [], [], []
    for j, name in enumerate(names):
        idx, d = mh.load_target(name)
        rows.append((3 * idx[:, None] + np.arange(3)).ravel())
        cols.append(np.full(3 * len(idx), j))
        vals.append(d.ravel())
    rows, cols, vals = (np.concatenate(a) if a else np.zeros(0) for a in (rows, cols, vals))
    # a target listing a vertex twice adds both deltas (as MakeHuman does): csr sums duplicates
    return csr_matrix((vals, (rows.astype(np.int64), cols.astype(np.int64))), shape=(3 * n_vertices, len(names)))


@lru_cache(maxsize=2)
def target_matrix(names: tuple[str, ...], on_disk: bool = False):
    """All `names` targets stacked as one sparse matrix, made once per process.

    Returns ({name: column}, (3 * 19158, len(names)) scipy CSR matrix of deltas in mm). With on_disk
    (the population's stack: parsing ~300 text targets takes seconds) a copy in $FACEFIT_HOME/cache,
    keyed by the names and the unit, is read instead and remade when a target file is newer.
    """
    import hashlib
    import os

    from scipy.sparse import csr_matrix

    from ..assets import asset_path, facefit_home

    n = len(mh.load_base_mesh()["vertices"])
    if not on_disk:
        return {name: j for j, name in enumerate(names)}, _stack_targets(names, n)
    unit = float(load_config()["assets"]["makehuman_unit_mm"])
    digest = hashlib.sha256(("\n".join(names) + f"\n{unit!r}\n{n}").encode()).hexdigest()[:16]
    cache = facefit_home() / "cache" / f"synth_targets_{digest}.npz"
    root = asset_path("targets")
    newest = max((os.stat(root / f"{t}.target.gz").st_mtime for t in names), default=0.0)
    M = None
    if cache.is_file() and cache.stat().st_mtime >= newest:
        try:
            z = np.load(cache, allow_pickle=False)
            M = csr_matrix((z["data"], z["indices"], z["indptr"]), shape=tuple(z["shape"]))
        except (OSError, ValueError, KeyError):
            M = None  # a damaged cache is remade
    if M is None:
        M = _stack_targets(names, n)
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_name(f"{cache.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, data=M.data, indices=M.indices, indptr=M.indptr, shape=np.array(M.shape))
        os.replace(tmp, cache)
    return {name: j for j, name in enumerate(names)}, M


def apply_targets(base_vertices: np.ndarray, weights: dict[str, float],
                  names: tuple[str, ...] | None = None) -> np.ndarray:
    """base (n, 3) mm plus sum of weight * target deltas: (n, 3).

    One sparse matrix-vector product over the stacked targets `names` (kept per process and on disk:
    give the same tuple for every subject), or, without names, over the weights' own targets.
    """
    v = np.asarray(base_vertices, np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise FacefitError(f"base vertices must be (n, 3), got {v.shape}: pass the base mesh's vertices")
    col, M = target_matrix(tuple(sorted(weights)), False) if names is None else target_matrix(tuple(names), True)
    if M.shape[0] != v.size:
        raise FacefitError(f"targets are for {M.shape[0] // 3} vertices, got {len(v)}: pass the base mesh's vertices")
    missing = [t for t in weights if t not in col]
    if missing:
        raise FacefitError(f"target {missing[0]} is not among the stacked targets: pass names that include it")
    w = np.zeros(M.shape[1])
    for name, x in weights.items():
        w[col[name]] += x
    return v + (M @ w).reshape(-1, 3)


@lru_cache(maxsize=1)
def _head_base_indices() -> np.ndarray:
    from ..generic import load_generic_head

    bi = load_generic_head().base_index
    return bi[bi >= 0]


def subject_base_vertices(params: dict, cfg: dict | None = None) -> np.ndarray:
    """The subject's (19158, 3) base-mesh vertices in mm, rigidly aligned onto the base head.

    Macro targets move and turn the head (body height, posture); a rotation+translation
    Procrustes of the head vertices onto the base head's puts every subject in one head position.
    """
    for key in ("gender", "age", "muscle", "weight", "race", "sliders"):
        if key not in params:
            raise FacefitError(f"subject parameters lack '{key}': make them with sample_subjects")
    base = mh.load_base_mesh()["vertices"]
    names = population_target_names(cfg)  # one stacked matrix per process for every subject
    v = apply_targets(base, half_macro_weights(macro_weights(params), cfg), names)
    head = _head_base_indices()
    T = procrustes(v[head], base[head])
    v = v @ T[:3, :3].T + T[:3, 3]
    # local targets are defined on the aligned head
    v = apply_targets(v, local_weights(params, cfg), names)
    return apply_free_form(v, params.get("free_form", []))
