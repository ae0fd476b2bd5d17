"""Anthropometric measurements of heads in the generic topology (paper section 5.2).

Five types, each a vectorised function of landmark positions in the head frame (x subject's left,
y up, z forward; Frankfurt plane through the tragions and orbitales, recomputed on every head):

* shortest     ||b - a||                                                    mm
* axial        (b - a) . e_axis (signed, the catalogue orders it positive)  mm
* tangential   length of a fixed surface curve from a to b (see below)      mm
* inclination  angle in [0, 180] of (b - a), projected into a head-frame
               plane, against the upward vertical (+y) or the Frankfurt
               horizontal (+x frontal / transverse, +z sagittal)             deg
* angle        angle a-b-c at the middle landmark b                          deg

Tangential curves: found once on a reference head (the database's mean at build-model, else the
generic head): the exact geodesic between the two landmarks (edge flips, potpourri3d), kept as the
points where it crosses mesh edges, each a fixed blend (1 - t) v_i + t v_j. Any head in the generic
topology is measured along the same edge points, so the curve follows the anatomy and costs one
gather; on another head it is the corresponding curve, not that head's own geodesic (a little
longer: docs/shape_model.md gives the difference). `tangential_method = "normal_section"` uses the
shortest of two plane cuts (through the landmarks, holding the head frame's forward axis or the
mean normal) and the edge path instead; "graph" the shortest path along mesh edges.

`Measurer` precomputes every index once; `measure(V)` takes (n, 3) vertices and `measure_batch(V)`
(k, n, 3); both only touch the `vertex_ids` they need, and `measure_subset` takes those directly,
which is what the refinement and sliders call.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..errors import FacefitError

CATALOG_FILE = Path(__file__).resolve().parent.parent / "data" / "measurements.json"
TYPES = ("shortest", "axial", "tangential", "inclination", "angle")
UNITS = {"mm": "length", "deg": "angle"}
AXES = {"x": 0, "y": 1, "z": 2}
# plane -> (its two axes, the Frankfurt horizontal's axis in it)
PLANES = {"frontal": ((0, 1), 0), "sagittal": ((2, 1), 2), "transverse": ((0, 2), 0)}
FRAME_LANDMARKS = ("t_l", "t_r", "or_l", "or_r")


@dataclass(frozen=True)
class Measurement:
    """One catalogue entry: name 'feature.name', its landmarks (2, or 3 for an angle), type, unit;
    axis for axial, plane and reference for inclination."""

    name: str
    label: str
    type: str
    landmarks: tuple[str, ...]
    unit: str
    axis: str | None = None
    plane: str | None = None
    reference: str | None = None

    @property
    def feature(self) -> str:
        return self.name.split(".", 1)[0]

    def to_dict(self) -> dict:
        d = {"name": self.name, "label": self.label, "feature": self.feature, "type": self.type,
             "unit": self.unit, "landmarks": list(self.landmarks)}
        for k in ("axis", "plane", "reference"):
            if getattr(self, k) is not None:
                d[k] = getattr(self, k)
        return d


def _check_entry(e: dict, landmark_names) -> Measurement:
    name = e.get("name", "?")
    if e.get("type") not in TYPES:
        raise FacefitError(f"measurement {name}: type {e.get('type')!r} is not one of {', '.join(TYPES)}")
    need = 3 if e["type"] == "angle" else 2
    lms = tuple(e.get("landmarks", ()))
    if len(lms) != need:
        raise FacefitError(f"measurement {name}: a {e['type']} needs {need} landmarks, got {list(lms)}")
    unknown = [n for n in lms if n not in landmark_names]
    if unknown:
        raise FacefitError(f"measurement {name}: unknown landmarks {unknown}: use the generic head's landmark names")
    if "." not in name:
        raise FacefitError(f"measurement name {name!r} must read feature.name (e.g. nose.width)")
    unit = "deg" if e["type"] in ("inclination", "angle") else "mm"
    if e.get("unit", unit) != unit:
        raise FacefitError(f"measurement {name}: a {e['type']} is in {unit}, not {e.get('unit')}")
    if e["type"] == "axial" and e.get("axis") not in AXES:
        raise FacefitError(f"measurement {name}: an axial distance needs axis x, y or z")
    if e["type"] == "inclination" and (e.get("plane") not in PLANES or e.get("reference") not in ("vertical", "horizontal")
                                       or (e.get("plane") == "transverse" and e.get("reference") == "vertical")):
        raise FacefitError(f"measurement {name}: an inclination needs plane frontal/sagittal/transverse and reference "
                           "vertical/horizontal (the transverse plane has no vertical)")
    return Measurement(name, e.get("label", name), e["type"], lms, unit, e.get("axis"), e.get("plane"), e.get("reference"))


def parse_catalog(entries: list[dict], landmark_names) -> tuple[Measurement, ...]:
    """Catalogue entries (dicts as in facefit/data/measurements.json) checked against landmark names."""
    out = tuple(_check_entry(e, set(landmark_names)) for e in entries)
    names = [m.name for m in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise FacefitError(f"measurement names {dup} appear twice in the catalogue: make them unique")
    return out


@lru_cache(maxsize=1)
def load_catalog() -> tuple[Measurement, ...]:
    """The shipped catalogue (facefit/data/measurements.json), checked against the generic head."""
    from ..generic import load_generic_head

    data = json.loads(CATALOG_FILE.read_text())
    return parse_catalog(data["measurements"], measured_points(load_generic_head()))


def measured_points(head) -> dict[str, int]:
    """{name: head vertex} of the points measurements may use: the 38 Farkas landmarks and, where the
    generic head has them, the ears' points (ear_l_sa, ...)."""
    out = dict(head.points("landmarks"))
    try:
        out.update(head.points("ear_points"))
    except FacefitError:
        pass
    return out


# ----------------------------------------------------------------------------------------------------
# geometric helpers
def _angle(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angles (deg) between vectors u, v (..., d): atan2 of |u x v| and u . v, accurate near 0 and 180."""
    if u.shape[-1] == 2:
        cross = np.abs(u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0])
    else:
        cross = np.linalg.norm(np.cross(u, v), axis=-1)
    return np.degrees(np.arctan2(cross, (u * v).sum(-1)))


# ----------------------------------------------------------------------------------------------------
# tangential curves on the generic head
def normal_section_path(vertices: np.ndarray, faces: np.ndarray, a: int, b: int,
                        direction: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The surface curve from vertex a to vertex b cut by the plane through both that holds `direction`
    (3,) (default: the mean of their vertex normals), the shorter arc. vertices (n, 3), faces (m, 3).
    Returns (i (p,), j (p,), t (p,)): curve point q = (1 - t) v_i + t v_j, from a (i = j = a) to b.
    FacefitError when the plane's cut through a does not reach b (the surface folds between them)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    V = np.asarray(vertices, np.float64)
    d = V[b] - V[a]
    if direction is None:
        from ..mesh import vertex_normals

        nrm = vertex_normals(V, faces)
        up = nrm[a] + nrm[b]
    else:
        up = np.asarray(direction, np.float64)
    pn = np.cross(d, up)
    if np.linalg.norm(pn) < 1e-12:
        pn = np.cross(d, [0.0, 0.0, 1.0])
    pn /= np.linalg.norm(pn)
    s = (V - V[a]) @ pn
    s[np.abs(s) < 1e-9] = 1e-9  # a vertex exactly on the plane counts as in front (a and b are nodes)
    s[[a, b]] = 0.0
    # crossing edges: the nodes of the cut graph (edge id per sorted vertex pair), plus a and b
    E = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    E.sort(1)
    key = E[:, 0] * len(V) + E[:, 1]
    ukey, inv = np.unique(key, return_inverse=True)
    ue = np.stack([ukey // len(V), ukey % len(V)], 1)
    si, sj = s[ue[:, 0]], s[ue[:, 1]]
    cross = (si * sj < 0)
    t = np.where(cross, si / np.where(cross, si - sj, 1.0), 0.0)
    pts = V[ue[:, 0]] * (1 - t)[:, None] + V[ue[:, 1]] * t[:, None]
    ne = len(ue)
    na, nb = ne, ne + 1
    P = np.vstack([pts, V[a], V[b]])
    inv = inv.reshape(3, -1).T  # (m, 3) edge ids of each face: (01, 12, 20)
    rows, cols = [], []
    cf = cross[inv]  # (m, 3)
    two = cf.sum(1) == 2
    ids = inv[two][cf[two]].reshape(-1, 2)
    rows.append(ids[:, 0])
    cols.append(ids[:, 1])
    for v, node in ((a, na), (b, nb)):
        has = (faces == v).any(1)
        # the edge opposite v in each of its faces
        pos = np.argmax(faces[has] == v, axis=1)
        opp = inv[has][np.arange(has.sum()), (pos + 1) % 3]
        ok = cross[opp]
        rows.append(np.full(ok.sum(), node))
        cols.append(opp[ok])
    both = (faces == a).any(1) & (faces == b).any(1)
    if both.any():
        rows.append(np.array([na]))
        cols.append(np.array([nb]))
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    w = np.linalg.norm(P[r] - P[c], axis=1) + 1e-12
    G = sp.coo_matrix((w, (r, c)), shape=(ne + 2, ne + 2)).tocsr()
    dist, pred = dijkstra(G, directed=False, indices=na, return_predecessors=True)
    if not np.isfinite(dist[nb]):
        raise FacefitError(f"no surface curve joins vertices {a} and {b} on the generic head: fix the catalogue")
    chain = [nb]
    while chain[-1] != na:
        chain.append(pred[chain[-1]])
    chain = chain[::-1]
    ii, jj, tt = [], [], []
    for node in chain:
        if node == na:
            ii.append(a)
            jj.append(a)
            tt.append(0.0)
        elif node == nb:
            ii.append(b)
            jj.append(b)
            tt.append(0.0)
        else:
            ii.append(ue[node, 0])
            jj.append(ue[node, 1])
            tt.append(t[node])
    return np.array(ii), np.array(jj), np.array(tt)


def graph_path(vertices: np.ndarray, faces: np.ndarray, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shortest path along mesh edges from a to b, in the (i, j, t) form of normal_section_path."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    from ..mesh import edges_unique

    E = edges_unique(faces)
    w = np.linalg.norm(vertices[E[:, 0]] - vertices[E[:, 1]], axis=1)
    G = sp.coo_matrix((w, (E[:, 0], E[:, 1])), shape=(len(vertices),) * 2).tocsr()
    _, pred = dijkstra(G, directed=False, indices=a, return_predecessors=True)
    chain = [b]
    while chain[-1] != a:
        if pred[chain[-1]] < 0:
            raise FacefitError(f"no mesh path joins vertices {a} and {b}")
        chain.append(pred[chain[-1]])
    chain = np.array(chain[::-1])
    return chain, chain, np.zeros(len(chain))


def geodesic_path(vertices: np.ndarray, faces: np.ndarray, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The exact (locally shortest) geodesic from vertex a to vertex b, by edge flips (potpourri3d's
    EdgeFlipGeodesicSolver, started from the edge path), as points on mesh edges (i, j, t) like
    normal_section_path. FacefitError when potpourri3d is missing or the solver fails."""
    try:
        import potpourri3d as pp3d
    except ImportError:
        raise FacefitError("exact geodesics need potpourri3d (pip install potpourri3d)") from None
    from scipy.spatial import cKDTree

    from ..mesh import edges_unique

    V = np.asarray(vertices, np.float64)
    try:
        P = np.asarray(pp3d.EdgeFlipGeodesicSolver(V, np.asarray(faces, np.int64)).find_geodesic_path(int(a), int(b)))
    except Exception as exc:  # the solver's own errors (non-manifold input, ...)
        raise FacefitError(f"the geodesic from {a} to {b} failed ({exc})") from None
    E = edges_unique(faces)
    A, B = V[E[:, 0]], V[E[:, 1]]
    tree = cKDTree(0.5 * (A + B))
    ii, jj, tt = [a], [a], [0.0]
    for p in P[1:-1]:
        _, cand = tree.query(p, k=min(24, len(E)))
        d = B[cand] - A[cand]
        t = np.clip(((p - A[cand]) * d).sum(1) / np.maximum((d * d).sum(1), 1e-300), 0.0, 1.0)
        dist = np.linalg.norm(A[cand] + t[:, None] * d - p, axis=1)
        k = int(dist.argmin())
        e = E[cand[k]]
        ii.append(int(e[0]))
        jj.append(int(e[1]))
        tt.append(float(t[k]))
    ii.append(b)
    jj.append(b)
    tt.append(0.0)
    return np.array(ii), np.array(jj), np.array(tt)


def surface_curve(vertices: np.ndarray, faces: np.ndarray, a: int, b: int, forward: np.ndarray,
                  method: str = "geodesic") -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], str]:
    """The tangential curve from a to b on the reference surface `vertices` (n, 3): with method
    'geodesic' the exact geodesic (geodesic_path); with 'normal_section' the shortest of the plane cut
    holding the head frame's forward axis (the face seen from the front), the one holding the mean
    normal, and the mesh edge path; with 'graph' the edge path. Returns ((i, j, t), the method used)."""
    if method == "geodesic":
        return geodesic_path(vertices, faces, a, b), "geodesic"
    best = graph_path(vertices, faces, a, b), "graph"
    if method == "normal_section":
        # every candidate lies on the surface, so each is an upper bound of the geodesic: keep the shortest
        for how, direction in (("plane_forward", forward), ("plane_normal", None)):
            try:
                c = normal_section_path(vertices, faces, a, b, direction), how
            except FacefitError:
                continue
            if curve_length(vertices, *c[0]) < curve_length(vertices, *best[0]):
                best = c
    return best


def curve_length(vertices: np.ndarray, i: np.ndarray, j: np.ndarray, t: np.ndarray) -> float:
    """Length (mm) of a curve given as edge points (1 - t) v_i + t v_j on vertices (n, 3)."""
    P = vertices[i] * (1 - t)[:, None] + vertices[j] * t[:, None]
    return float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())


# ----------------------------------------------------------------------------------------------------
class Measurer:
    """All measurements of a catalogue on heads in the generic topology, precomputed once.

    vertex_ids (r,) int: the head vertices the measurements read (landmarks and curve edges);
    measure(V (n, 3)) -> (m,), measure_batch(V (k, n, 3)) -> (k, m), measure_subset(V[..., vertex_ids, :]).
    """

    def __init__(self, catalog, head=None, tangential_method: str = "geodesic",
                 curves: list | None = None, curve_methods: list[str] | None = None,
                 reference: np.ndarray | None = None):
        """catalog: Measurement entries; head: the generic head (default loaded); curves: the
        tangential curves [(i, j, t)] computed before (a saved model's), else found here on
        `reference` (n, 3) vertices (default: the generic head's; build-model uses the database's mean)."""
        from ..generic import load_generic_head

        head = head or load_generic_head()
        self.catalog = tuple(catalog)
        self.names = [m.name for m in self.catalog]
        self.units = [m.unit for m in self.catalog]
        self.tangential_method = tangential_method
        lm = measured_points(head)
        missing = [n for n in FRAME_LANDMARKS if n not in lm]
        if missing:
            raise FacefitError(f"the generic head lacks the head-frame landmarks {missing}")
        # curves first, on the generic head
        n_tangential = sum(m.type == "tangential" for m in self.catalog)
        if curves is not None and len(curves) != n_tangential:
            raise FacefitError(f"{len(curves)} saved surface curves for {n_tangential} tangential measurements: "
                               "build the model again")
        reuse = curves is not None
        curves = [tuple(np.asarray(a) for a in c) for c in curves] if reuse else []
        self.curve_methods = list(curve_methods or ["saved"] * len(curves)) if reuse else []
        forward = head.head_frame()[2, :3]
        for m in self.catalog:
            if m.type == "tangential" and not reuse:
                c, how = surface_curve(head.vertices if reference is None else reference, head.faces,
                                       lm[m.landmarks[0]], lm[m.landmarks[1]], forward, tangential_method)
                curves.append(c)
                self.curve_methods.append(how)
        used_lm = sorted({n for m in self.catalog for n in m.landmarks} | set(FRAME_LANDMARKS))
        ids = [lm[n] for n in used_lm]
        for i, j, _ in curves:
            ids.extend(i.tolist())
            ids.extend(j.tolist())
        self.vertex_ids = np.unique(np.array(ids, np.int64))
        local = {int(v): k for k, v in enumerate(self.vertex_ids)}
        self._lm_local = {n: local[lm[n]] for n in used_lm}
        self._frame = np.array([self._lm_local[n] for n in FRAME_LANDMARKS])
        # per type: local index arrays
        self._groups = {}
        for typ in TYPES:
            rows = [k for k, m in enumerate(self.catalog) if m.type == typ]
            if not rows:
                continue
            L = np.array([[self._lm_local[n] for n in self.catalog[k].landmarks] for k in rows])
            g = {"rows": np.array(rows), "lm": L}
            if typ == "axial":
                g["axis"] = np.array([AXES[self.catalog[k].axis] for k in rows])
            if typ == "inclination":
                pl = [PLANES[self.catalog[k].plane] for k in rows]
                g["ax0"] = np.array([p[0][0] for p in pl])
                g["ax1"] = np.array([p[0][1] for p in pl])
                # reference direction in the plane's 2D coordinates
                ref = []
                for k, p in zip(rows, pl):
                    (u, v), horiz = p
                    if self.catalog[k].reference == "vertical":
                        ref.append([0.0, 1.0] if v == 1 else [1.0, 0.0] if u == 1 else [0.0, 0.0])
                    else:
                        ref.append([1.0, 0.0] if u == horiz else [0.0, 1.0])
                g["ref"] = np.array(ref)
            self._groups[typ] = g
        if curves:
            ci = np.concatenate([c[0] for c in curves])
            cj = np.concatenate([c[1] for c in curves])
            self._curve_i = np.array([local[int(v)] for v in ci])
            self._curve_j = np.array([local[int(v)] for v in cj])
            self._curve_t = np.concatenate([c[2] for c in curves])[:, None]
            seg_of = np.concatenate([np.full(len(c[0]), k) for k, c in enumerate(curves)])
            self._seg_valid = seg_of[1:] == seg_of[:-1]  # segments inside one curve
            seg_curve = seg_of[1:][self._seg_valid]
            self._seg_sum = np.zeros((len(seg_curve), len(curves)))
            self._seg_sum[np.arange(len(seg_curve)), seg_curve] = 1.0  # segments -> their curve's length
        self.curves = curves

    def index(self, name: str) -> int:
        return self.names.index(name)

    def measure(self, vertices: np.ndarray) -> np.ndarray:
        """(m,) measurements of one head (n, 3) mm."""
        return self.measure_subset(np.asarray(vertices, np.float64)[self.vertex_ids][None])[0]

    def measure_batch(self, vertices: np.ndarray) -> np.ndarray:
        """(k, m) measurements of k heads (k, n, 3) mm."""
        return self.measure_subset(np.asarray(vertices, np.float64)[:, self.vertex_ids])

    def measure_subset(self, S: np.ndarray) -> np.ndarray:
        """(k, m) measurements from the measured vertices only, S (k, r, 3) = V[:, vertex_ids]."""
        k = S.shape[0]
        out = np.empty((k, len(self.catalog)))
        F = S[:, self._frame]
        from ..generic import head_frame_rotations  # the generic head's own frame, batched

        R, origin = head_frame_rotations(F[:, 0], F[:, 1], F[:, 2], F[:, 3])
        g = self._groups.get("shortest")
        if g is not None:
            L = g["lm"]
            out[:, g["rows"]] = np.linalg.norm(S[:, L[:, 1]] - S[:, L[:, 0]], axis=-1)
        g = self._groups.get("axial")
        if g is not None:
            L = g["lm"]
            d = S[:, L[:, 1]] - S[:, L[:, 0]]  # (k, q, 3)
            axes = R[:, g["axis"]]  # (k, q, 3)
            out[:, g["rows"]] = (d * axes).sum(-1)  # signed: no kink; the catalogue orders it positive
        g = self._groups.get("inclination")
        if g is not None:
            L = g["lm"]
            d = np.einsum("kqc,kac->kqa", S[:, L[:, 1]] - S[:, L[:, 0]], R)  # in the head frame
            q = np.arange(len(L))
            d2 = np.stack([d[:, q, g["ax0"]], d[:, q, g["ax1"]]], -1)
            out[:, g["rows"]] = _angle(d2, np.broadcast_to(g["ref"], d2.shape))
        g = self._groups.get("angle")
        if g is not None:
            L = g["lm"]
            out[:, g["rows"]] = _angle(S[:, L[:, 0]] - S[:, L[:, 1]], S[:, L[:, 2]] - S[:, L[:, 1]])
        g = self._groups.get("tangential")
        if g is not None:
            P = S[:, self._curve_i] * (1 - self._curve_t) + S[:, self._curve_j] * self._curve_t
            seg = np.linalg.norm(P[:, 1:] - P[:, :-1], axis=-1)[:, self._seg_valid]  # (k, s)
            out[:, g["rows"]] = seg @ self._seg_sum
        return out

    def as_dict(self, values: np.ndarray, decimals: int = 4) -> dict[str, float]:
        return {n: round(float(v), decimals) for n, v in zip(self.names, values)}
