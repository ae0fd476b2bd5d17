"""The generic head: cut from the MakeHuman base mesh, triangulated, eye openings closed, annotated.

Every generic-head vertex is a fixed linear combination of base-mesh vertices (`weights`, a sparse
(n_head, n_base) matrix), so any MakeHuman subject (base vertices + targets) maps into the generic
topology exactly: `weights @ subject_base_vertices`. Annotations (feature points, landmarks,
regions, ear points) are stored as base-mesh vertex indices in facefit/data/*.json.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from . import makehuman as mh
from .config import config_hash, load_config, section
from .errors import FacefitError
from .head_config import AssetsConfig, GenericConfig
from .mesh import Mesh, boundary_loops, connected_components

DATA_DIR = Path(__file__).resolve().parent / "data"


def _cut_keep(vertices: np.ndarray, cfg: GenericConfig) -> np.ndarray:
    """(n,) bool: base vertices above the tilted neck plane."""
    unit = section(load_config(), "assets", AssetsConfig).makehuman_unit_mm
    y0 = cfg.neck_cut_y * unit
    slope = np.tan(np.radians(cfg.neck_cut_tilt_deg))
    return vertices[:, 1] > y0 + slope * vertices[:, 2]


@dataclass
class GenericHead:
    """The generic head mesh and its annotations.

    vertices (n, 3) float mm, MakeHuman frame (x subject's left, y up, z forward);
    faces (m, 3) int; face_uv (m, 3, 2) MakeHuman texture coordinates per corner (v up);
    weights sparse (n, n_base): vertices = weights @ base_vertices;
    base_index (n,) int: the base vertex each head vertex is (-1 for added vertices).
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_uv: np.ndarray
    weights: sp.csr_matrix
    base_index: np.ndarray
    annotations: dict = field(default_factory=dict)

    @property
    def mesh(self) -> Mesh:
        return Mesh(self.vertices, self.faces)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def head_index(self, base_indices) -> np.ndarray:
        """Generic-head vertex indices of base-mesh vertex indices (error if one was cut away)."""
        base_indices = np.asarray(base_indices, np.int64)
        lut = self._base_to_head()
        out = lut[base_indices]
        if (out < 0).any():
            bad = base_indices[out < 0][:5].tolist()
            raise FacefitError(f"base vertices {bad} are not on the generic head: fix the annotation file")
        return out

    def _base_to_head(self) -> np.ndarray:
        n_base = self.weights.shape[1]
        lut = np.full(n_base, -1, np.int64)
        ok = self.base_index >= 0
        lut[self.base_index[ok]] = np.nonzero(ok)[0]
        return lut

    def from_base(self, base_vertices: np.ndarray) -> np.ndarray:
        """A subject's (n_base, 3) base-mesh vertices in generic topology: (n, 3)."""
        return np.asarray(self.weights @ base_vertices)

    # annotation accessors -------------------------------------------------------------
    def points(self, kind: str) -> dict[str, int]:
        """{name: head vertex index} for kind in 'feature_points', 'landmarks', 'ear_points'."""
        ann = self.annotations.get(kind)
        if ann is None:
            raise FacefitError(f"the generic head has no '{kind}' annotation: add facefit/data/{kind}.json")
        names = list(ann)
        idx = self.head_index([ann[n] for n in names])
        return dict(zip(names, idx.tolist()))

    def region(self, name: str) -> np.ndarray:
        """Head vertex indices of one region ('eyes', 'nose', 'mouth', 'chin')."""
        regions = self.annotations.get("regions", {})
        if name not in regions:
            raise FacefitError(f"unknown region '{name}': expected one of {sorted(regions)}")
        return self.head_index(regions[name])

    def region_names(self) -> list[str]:
        """Names of the feature regions, in file order."""
        return list(self.annotations.get("regions", {}))

    def groups(self, kind: str = "feature_points") -> dict[str, list[str]]:
        """{group: [point names in polyline order]} of an annotation file (e.g. the 2D feature mask)."""
        return dict(self.annotations.get(f"{kind}.groups", {}))

    def fingerprint(self) -> str:
        """A short hash of this head: topology, rest shape (to 1 um), landmarks, regions and ears. Fits
        record it (report.json "generic_head") and shape models too, so that either made on another
        generic head is refused."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.faces, np.int64).tobytes())
        h.update(np.round(self.vertices, 3).astype(np.float64).tobytes())
        h.update(json.dumps(self.points("landmarks"), sort_keys=True).encode())
        regions = {r: self.region(r).tolist() for r in self.region_names()}
        regions["ears"] = np.concatenate([self.ear_vertices("l"), self.ear_vertices("r")]).tolist()
        h.update(json.dumps(regions, sort_keys=True).encode())
        return h.hexdigest()[:16]

    def ear_vertices(self, side: str) -> np.ndarray:
        """Head vertex indices (k,) int of one ear, side 'l' or 'r' (the subject's own side)."""
        sets = self.annotations.get("ear_points.vertex_sets", {})
        key = f"ear_{side}"
        if key not in sets:
            raise FacefitError(f"no vertex set '{key}' in facefit/data/ear_points.json: side must be 'l' or 'r'")
        return self.head_index(sets[key])

    def ear_box(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (lo (3,), hi (3,)) mm of one ear in the MakeHuman frame."""
        P = self.vertices[self.ear_vertices(side)]
        return P.min(0), P.max(0)

    def landmark_positions(self, vertices: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """{landmark name: (3,)} on these (n, 3) generic-topology vertices (default: the generic head)."""
        V = self.vertices if vertices is None else np.asarray(vertices, np.float64)
        return {k: V[i] for k, i in self.points("landmarks").items()}

    def head_frame(self, vertices: np.ndarray | None = None) -> np.ndarray:
        """4x4 rigid similarity (scale 1) from the MakeHuman frame to the head frame.

        Head frame: origin midway between the tragions t_l, t_r; x towards t_l (subject's left);
        z forward, in the Frankfurt plane through t_l, t_r and the orbitales' midpoint; y = z x x up.
        Derived from the landmarks on `vertices` (n, 3) (default: the generic head), so nothing is stored.
        """
        return head_frame_from_landmarks(self.landmark_positions(vertices))

    def cylinder(self, vertices: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The cylinder of the cylindrical texture, in the MakeHuman frame.

        Returns dict(axis_point (3,), axis_dir (3,) up, seam_dir (3,) unit, perpendicular to the axis,
        pointing to the back of the head where the texture's u wraps).
        """
        T = self.head_frame(vertices)
        R = T[:3, :3]
        origin = -R.T @ T[:3, 3]
        return {"axis_point": origin, "axis_dir": R[1].copy(), "seam_dir": -R[2].copy()}


def head_frame_rotations(t_l: np.ndarray, t_r: np.ndarray, or_l: np.ndarray,
                         or_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The head frames of one or k heads (see GenericHead.head_frame) from their tragions and
    orbitales, each (3,) or (k, 3): (R (3, 3) or (k, 3, 3), rows x, y, z in the input frame;
    origin (3,) or (k, 3)). Batched for the measurements of many heads; no checks (NaN where the
    landmarks are degenerate: head_frame_from_landmarks checks one head's)."""
    origin = 0.5 * (t_l + t_r)
    x = t_l - t_r
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    fwd = 0.5 * (or_l + or_r) - origin
    z = fwd - (fwd * x).sum(-1, keepdims=True) * x
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-2), origin


def head_frame_from_landmarks(landmarks: dict[str, np.ndarray]) -> np.ndarray:
    """4x4 rigid transform to the head frame from landmarks {t_l, t_r, or_l, or_r: (3,)} (see GenericHead.head_frame)."""
    missing = [k for k in ("t_l", "t_r", "or_l", "or_r") if k not in landmarks]
    if missing:
        raise FacefitError(f"the head frame needs landmarks {missing}: give tragions and orbitales")
    t_l, t_r, or_l, or_r = (np.asarray(landmarks[k], np.float64) for k in ("t_l", "t_r", "or_l", "or_r"))
    x = t_l - t_r
    if np.linalg.norm(x) < 1e-9:
        raise FacefitError("the tragions t_l and t_r coincide: check the landmarks")
    x = x / np.linalg.norm(x)
    fwd = 0.5 * (or_l + or_r) - 0.5 * (t_l + t_r)
    if np.linalg.norm(fwd - (fwd * x).sum() * x) < 1e-9:
        raise FacefitError("the orbitales lie on the tragion line: check the landmarks")
    R, origin = head_frame_rotations(t_l, t_r, or_l, or_r)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ origin
    return T


def _load_annotations() -> dict:
    """{file stem: base_vertices} for each facefit/data/<kind>.json; other keys of a file (groups,
    vertex_sets) are kept as '<stem>.<key>'."""
    out = {}
    for path in sorted(DATA_DIR.glob("*.json")):
        data = json.loads(path.read_text())
        out[path.stem] = data.get("base_vertices", data)
        if "base_vertices" in data:
            for key in ("groups", "vertex_sets"):
                if key in data:
                    out[f"{path.stem}.{key}"] = data[key]
    return out


def build_generic_head(cfg: GenericConfig | None = None) -> GenericHead:
    """Cut, triangulate and close the generic head from the cached MakeHuman assets (deterministic)."""
    cfg = cfg or section(load_config(), "generic", GenericConfig)
    base = mh.load_base_mesh()
    bv = base["vertices"]
    n_base = len(bv)
    body_gid = base["group_names"].index("body")
    is_body = base["quad_group"] == body_gid
    quads = base["quads"][is_body]
    quad_uv = base["quad_uv"][is_body]
    keep_v = _cut_keep(bv, cfg)
    keep_q = keep_v[quads].all(axis=1)
    quads, quad_uv = quads[keep_q], quad_uv[keep_q]

    # triangulate, carrying per-corner uvs along
    d02 = np.linalg.norm(bv[quads[:, 0]] - bv[quads[:, 2]], axis=1)
    d13 = np.linalg.norm(bv[quads[:, 1]] - bv[quads[:, 3]], axis=1)
    s = (d02 <= d13)[:, None]
    c1 = np.where(s, [0, 1, 2], [0, 1, 3])
    c2 = np.where(s, [0, 2, 3], [1, 2, 3])
    rows = np.arange(len(quads))[:, None]
    tris = np.concatenate([quads[rows, c1], quads[rows, c2]])
    tuv = np.concatenate([quad_uv[rows, c1], quad_uv[rows, c2]])
    ok = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])
    tris, tuv = tris[ok], tuv[ok]

    # keep the largest connected piece, renumber
    used = np.unique(tris)
    remap = np.full(n_base, -1, np.int64)
    remap[used] = np.arange(len(used))
    f = remap[tris]
    labels = connected_components(len(used), f)
    main = np.bincount(labels).argmax()
    fmask = labels[f[:, 0]] == main
    tris, tuv = tris[fmask], tuv[fmask]
    base_index = np.unique(tris)
    remap[:] = -1
    remap[base_index] = np.arange(len(base_index))
    faces = remap[tris]
    uv = base["uv"]
    face_uv = np.where(tuv[..., None] >= 0, uv[np.maximum(tuv, 0)], 0.0)

    w_rows = [sp.csr_matrix((np.ones(len(base_index)), (np.arange(len(base_index)), base_index)),
                            shape=(len(base_index), n_base))]
    new_faces = []
    n_head = len(base_index)
    if cfg.close_openings:
        # every opening but the neck (the mouth slit) is closed by a fan to its centroid
        for loop in boundary_loops(faces)[1:]:
            k = len(loop)
            w_rows.append(sp.csr_matrix((np.full(k, 1.0 / k), (np.zeros(k, np.int64), base_index[loop])),
                                        shape=(1, n_base)))
            nxt = np.roll(loop, -1)
            # boundary loops run with the mesh's orientation; the new faces go the other way round
            new_faces.append(np.stack([nxt, loop, np.full(k, n_head)], 1))
            n_head += 1
    W = sp.vstack(w_rows).tocsr()
    if new_faces:
        add = np.concatenate(new_faces)
        faces = np.concatenate([faces, add])
        face_uv = np.concatenate([face_uv, np.zeros((len(add), 3, 2))])
    vertices = np.asarray(W @ bv)
    base_idx = np.concatenate([base_index, np.full(n_head - len(base_index), -1)])
    return GenericHead(vertices, faces, face_uv, W, base_idx, _load_annotations())


@lru_cache(maxsize=1)
def load_generic_head() -> GenericHead:
    """The generic head, built once per configuration and cached as .npz in $FACEFIT_HOME."""
    from .assets import facefit_home

    cfg = section(load_config(), "generic", GenericConfig)
    # the key covers the configuration and the code that builds the head, so an edit never reuses a stale cache
    code = hashlib.sha256(Path(__file__).read_bytes() + Path(mh.__file__).read_bytes()).hexdigest()[:12]
    key = config_hash({"generic": cfg.to_dict(), "code": code})
    cache = facefit_home() / "cache" / f"generic_head_{key}.npz"
    if cache.is_file():
        z = np.load(cache)
        W = sp.csr_matrix((z["w_data"], z["w_indices"], z["w_indptr"]), shape=tuple(z["w_shape"]))
        return GenericHead(z["vertices"], z["faces"], z["face_uv"], W, z["base_index"], _load_annotations())
    head = build_generic_head(cfg)
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_suffix(".tmp.npz")
    W = head.weights
    np.savez(tmp, vertices=head.vertices, faces=head.faces, face_uv=head.face_uv, base_index=head.base_index,
             w_data=W.data, w_indices=W.indices, w_indptr=W.indptr, w_shape=np.array(W.shape))
    tmp.replace(cache)
    return head
