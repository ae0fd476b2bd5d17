"""One small mesh type and the geometric operations the stages share (arrays in, arrays out)."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .errors import FacefitError


@dataclass
class Mesh:
    """A triangle mesh (or a point cloud when `faces` is empty).

    vertices: (n, 3) float64, millimetres inside the toolkit.
    faces: (m, 3) int64 vertex indices (may be (0, 3)).
    uv: (n, 2) float per-vertex texture coordinates in [0, 1], v up (OBJ convention), or None.
    vertex_colors: (n, 3) float in [0, 1], or None.
    texture: (h, w, 3) uint8 RGB image that `uv` points into, or None.
    """

    vertices: np.ndarray
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    uv: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    texture: np.ndarray | None = None

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if self.uv is not None:
            self.uv = np.asarray(self.uv, dtype=np.float64).reshape(-1, 2)
        if self.vertex_colors is not None:
            self.vertex_colors = np.asarray(self.vertex_colors, dtype=np.float64).reshape(-1, 3)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def is_point_cloud(self) -> bool:
        return len(self.faces) == 0

    def copy(self, **changes) -> "Mesh":
        out = replace(self, **changes)
        for name in ("vertices", "faces", "uv", "vertex_colors", "texture"):
            if name not in changes and getattr(out, name) is not None:
                setattr(out, name, getattr(out, name).copy())
        return out

    def transformed(self, T: np.ndarray) -> "Mesh":
        """The mesh under a 4x4 similarity transform (rotation, uniform scale, translation)."""
        return self.copy(vertices=apply_transform(T, self.vertices))

    def face_normals(self) -> np.ndarray:
        return face_normals(self.vertices, self.faces)

    def vertex_normals(self) -> np.ndarray:
        return vertex_normals(self.vertices, self.faces)

    def to_o3d(self):
        """open3d.geometry.TriangleMesh (or PointCloud when there are no faces)."""
        import open3d as o3d

        if self.is_point_cloud:
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.vertices))
            if self.vertex_colors is not None:
                pc.colors = o3d.utility.Vector3dVector(self.vertex_colors)
            return pc
        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices), o3d.utility.Vector3iVector(self.faces.astype(np.int32))
        )
        if self.vertex_colors is not None:
            m.vertex_colors = o3d.utility.Vector3dVector(self.vertex_colors)
        if self.uv is not None:
            # Open3D stores per-corner uvs with v down
            corner = self.uv[self.faces].reshape(-1, 2).copy()
            corner[:, 1] = 1.0 - corner[:, 1]
            m.triangle_uvs = o3d.utility.Vector2dVector(corner)
            m.triangle_material_ids = o3d.utility.IntVector(np.zeros(len(self.faces), np.int32))
            if self.texture is not None:
                m.textures = [o3d.geometry.Image(np.ascontiguousarray(self.texture))]
        return m

    @staticmethod
    def from_o3d(geom) -> "Mesh":
        import open3d as o3d

        if isinstance(geom, o3d.geometry.PointCloud):
            cols = np.asarray(geom.colors) if geom.has_colors() else None
            return Mesh(np.asarray(geom.points), vertex_colors=cols)
        v = np.asarray(geom.vertices)
        f = np.asarray(geom.triangles)
        cols = np.asarray(geom.vertex_colors) if geom.has_vertex_colors() else None
        uv = tex = None
        if geom.has_triangle_uvs() and len(f):
            corner = np.asarray(geom.triangle_uvs).reshape(-1, 3, 2)
            uv = np.zeros((len(v), 2))
            uv[f.ravel()] = corner.reshape(-1, 2)  # seams: last corner wins
            uv[:, 1] = 1.0 - uv[:, 1]
            if geom.has_textures() and len(geom.textures) and not geom.textures[0].is_empty():
                tex = np.asarray(geom.textures[0])[..., :3].copy()
        return Mesh(v, f, uv=uv, vertex_colors=cols, texture=tex)


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """points (n, 3) under the 4x4 matrix T."""
    T = np.asarray(T, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def face_normals(vertices: np.ndarray, faces: np.ndarray, unit: bool = True) -> np.ndarray:
    """(m, 3) normals (unit, or with length twice the triangle area)."""
    # the cross product per coordinate on contiguous columns: np.cross's products and differences, so
    # the same bits, in half the time (20 against 45 ms for 310k triangles)
    x, y, z = (np.ascontiguousarray(vertices[:, k]) for k in range(3))
    f0, f1, f2 = (np.ascontiguousarray(faces[:, k]) for k in range(3))
    ax, ay, az = x[f1] - x[f0], y[f1] - y[f0], z[f1] - z[f0]
    bx, by, bz = x[f2] - x[f0], y[f2] - y[f0], z[f2] - z[f0]
    n = np.empty((len(faces), 3), ax.dtype)
    n[:, 0] = ay * bz - az * by
    n[:, 1] = az * bx - ax * bz
    n[:, 2] = ax * by - ay * bx
    if unit:
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return n


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) area-weighted unit vertex normals."""
    fn = face_normals(vertices, faces, unit=False)
    if fn.dtype == np.float64:
        # one bincount per coordinate over the corners taken column by column: the sums in the order
        # of np.add.at per column (the same bits), without its per-element dispatch
        corners = np.ascontiguousarray(faces.T).ravel()
        vn = np.empty((len(vertices), 3))
        for k in range(3):
            vn[:, k] = np.bincount(corners, np.tile(fn[:, k], 3), len(vertices))
    else:  # bincount sums in float64: other types keep their own arithmetic
        vn = np.zeros_like(vertices)
        for k in range(3):
            np.add.at(vn, faces[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


def _edge_keys(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Directed edges (3m, 2) of the faces and one int64 key per undirected edge (1-D unique is fast)."""
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    return e, lo * (int(faces.max(initial=0)) + 1) + hi


def sorted_runs(key: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(order, starts, lengths) of the runs of equal values in key sorted by order.
    A sort beats np.unique here: numpy 2's hash-based unique is ~40x slower on 1M int64 keys."""
    order = np.argsort(key, kind="stable")
    k = key[order]
    starts = np.flatnonzero(np.concatenate([[True], k[1:] != k[:-1]])) if len(k) else np.zeros(0, np.int64)
    lengths = np.diff(np.append(starts, len(k)))
    return order, starts, lengths


def edges_unique(faces: np.ndarray) -> np.ndarray:
    """(e, 2) sorted unique undirected edges."""
    _, key = _edge_keys(faces)
    n = int(faces.max(initial=0)) + 1
    key = np.sort(key)
    key = key[np.concatenate([[True], key[1:] != key[:-1]])] if len(key) else key
    return np.stack([key // n, key % n], axis=1)


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(b, 2) edges used by exactly one face, oriented as in that face."""
    e, key = _edge_keys(faces)
    order, starts, lengths = sorted_runs(key)
    return e[order[starts[lengths == 1]]]


def boundary_vertex_mask(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    mask = np.zeros(n_vertices, bool)
    mask[boundary_edges(faces).ravel()] = True
    return mask


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Closed boundary loops as vertex index arrays, longest first."""
    be = boundary_edges(faces)
    nxt = {int(a): int(b) for a, b in be}
    loops, seen = [], set()
    for start in list(nxt):
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen and v in nxt:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        if len(loop) > 2:
            loops.append(np.array(loop))
    return sorted(loops, key=len, reverse=True)


# the sparse operators of small meshes (the generic head: a fit asks for its Laplacian 10 times and its
# adjacency 4 times, 3.5 and 1.5 ms each), by the faces' content; a copy is handed out each time
_TOPOLOGY: dict = {}
_TOPOLOGY_MAX_FACES = 50_000  # larger meshes (scans) are computed each time: they are not asked again
_TOPOLOGY_ENTRIES = 8


def _topology_memo(kind: str, n_vertices: int, faces: np.ndarray, make):
    """make()'s sparse matrix for (kind, n_vertices, faces), from _TOPOLOGY when the same faces were seen."""
    if len(faces) > _TOPOLOGY_MAX_FACES:
        return make()
    import hashlib

    f = np.ascontiguousarray(faces)
    key = (kind, int(n_vertices), f.dtype.str, f.shape, hashlib.blake2b(f.tobytes(), digest_size=16).digest())
    if key not in _TOPOLOGY:
        if len(_TOPOLOGY) >= _TOPOLOGY_ENTRIES:
            _TOPOLOGY.clear()
        _TOPOLOGY[key] = make()
    return _TOPOLOGY[key].copy()


def grow_rings(mask: np.ndarray, adjacency, rings: int) -> np.ndarray:
    """(n,) bool: mask (n,) bool and every vertex within `rings` edges of it (adjacency: vertex_adjacency's)."""
    out = np.asarray(mask, bool).copy()
    for _ in range(int(rings)):
        out |= (adjacency @ out.astype(np.float64)) > 0
    return out


def vertex_adjacency(n_vertices: int, faces: np.ndarray):
    """Symmetric (n, n) scipy.sparse CSR adjacency (1 where an edge joins two vertices)."""
    return _topology_memo("adjacency", n_vertices, faces, lambda: _vertex_adjacency(n_vertices, faces))


def _vertex_adjacency(n_vertices: int, faces: np.ndarray):
    import scipy.sparse as sp

    e = edges_unique(faces)
    data = np.ones(2 * len(e))
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    return sp.csr_matrix((data, (rows, cols)), shape=(n_vertices, n_vertices))


def uniform_laplacian(n_vertices: int, faces: np.ndarray):
    """(n, n) sparse L = I - D^-1 A (umbrella operator)."""
    return _topology_memo("laplacian", n_vertices, faces, lambda: _uniform_laplacian(n_vertices, faces))


def _uniform_laplacian(n_vertices: int, faces: np.ndarray):
    import scipy.sparse as sp

    A = _vertex_adjacency(n_vertices, faces)
    deg = np.asarray(A.sum(axis=1)).ravel()
    Dinv = sp.diags(1.0 / np.maximum(deg, 1))
    return sp.identity(n_vertices, format="csr") - Dinv @ A


def connected_components(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """(n,) component label per vertex (isolated vertices get their own label), numbered by each
    component's lowest vertex index (as scipy.sparse.csgraph numbers them). Union by the lower root
    with pointer jumping in numpy: a few rounds on a scan, and no SciPy, whose sparse and csgraph
    imports (0.2-0.5 s) would otherwise be the first thing the reading process of `facefit fit` waits for."""
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    root = np.arange(n_vertices)
    # two edges per face are enough to connect it
    a = np.concatenate([faces[:, 0], faces[:, 1]])
    b = np.concatenate([faces[:, 1], faces[:, 2]])
    while len(a):
        ra, rb = root[a], root[b]
        apart = ra != rb
        if not apart.any():
            break
        a, b, ra, rb = a[apart], b[apart], ra[apart], rb[apart]
        # every root here is a root (the jumps below end at roots): hook the higher onto the lower
        np.minimum.at(root, np.maximum(ra, rb), np.minimum(ra, rb))
        while True:
            jumped = root[root]
            if np.array_equal(jumped, root):
                break
            root = jumped
    # every vertex's root is its component's lowest vertex: label the roots in order (np.unique's
    # labels, without its hash table)
    return (np.cumsum(root == np.arange(n_vertices)) - 1)[root]


def submesh(mesh: Mesh, face_mask: np.ndarray) -> tuple[Mesh, np.ndarray]:
    """The faces where face_mask holds, with unused vertices dropped.

    Returns (mesh, kept) where kept (k,) are the old indices of the kept vertices.
    """
    faces = mesh.faces[np.asarray(face_mask, bool)]
    kept = np.unique(faces)
    remap = np.full(mesh.n_vertices, -1, np.int64)
    remap[kept] = np.arange(len(kept))
    return take_vertices(mesh, kept, remap[faces]), kept


def take_vertices(mesh: Mesh, kept: np.ndarray, faces: np.ndarray) -> Mesh:
    """The mesh's vertices `kept` (index array or bool mask) with their uv and colours, and `faces`
    (m, 3) already numbered in the kept vertices; the texture is shared."""
    return Mesh(
        mesh.vertices[kept],
        faces,
        uv=None if mesh.uv is None else mesh.uv[kept],
        vertex_colors=None if mesh.vertex_colors is None else mesh.vertex_colors[kept],
        texture=mesh.texture,
    )


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(face_normals(vertices, faces, unit=False), axis=1)


def bbox_diagonal(points: np.ndarray) -> float:
    return float(np.linalg.norm(points.max(0) - points.min(0)))


def check_finite(points: np.ndarray, what: str) -> None:
    if points.size == 0:
        raise FacefitError(f"{what} is empty: give a file with geometry in it")
    if not np.isfinite(points).all():
        raise FacefitError(f"{what} has NaN or infinite coordinates: clean the file or run facefit's cleanup")


def rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """Rotation matrices of rotation vectors (Rodrigues): w (3,) -> (3, 3), or w (h, 3) -> (h, 3, 3).
    The one conversion of the toolkit (the ICP steps, the pose hypotheses, the prior's similarity step)."""
    W = np.asarray(w, np.float64)
    if W.ndim == 1:  # one vector: the same formula on a single 3x3 (no batch axis to broadcast over)
        th = float(np.linalg.norm(W))
        if th < 1e-12:
            return np.eye(3)
        k = W / th
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
    th = np.linalg.norm(W, axis=1)
    k = W / np.maximum(th, 1e-12)[:, None]
    K = np.zeros((len(W), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    return np.eye(3) + np.sin(th)[:, None, None] * K + (1 - np.cos(th))[:, None, None] * (K @ K)


def procrustes(source: np.ndarray, target: np.ndarray, scale: bool = False,
               weights: np.ndarray | None = None) -> np.ndarray:
    """4x4 least-squares transform taking source (k, 3) onto target (k, 3), k >= 3 (Umeyama):
    rotation + translation, and a uniform scale when scale=True; weights (k,) >= 0 weigh the pairs.
    Never a reflection."""
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3 or len(source) < 3:
        raise FacefitError("Procrustes needs two (k, 3) point sets with k >= 3: check the inputs")
    w = np.full(len(source), 1.0 / len(source)) if weights is None else np.asarray(weights, np.float64) / np.sum(weights)
    mu_s, mu_t = w @ source, w @ target
    a, b = source - mu_s, target - mu_t
    U, S, Vt = np.linalg.svd((b * w[:, None]).T @ a)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    s = float((S * np.diag(D)).sum() / max(float(w @ (a * a).sum(1)), 1e-300)) if scale else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_t - s * R @ mu_s
    return T


def hull_agreement(points: np.ndarray, normals: np.ndarray, max_points: int = 20000, seed: int = 0) -> float:
    """How far the unit normals (n, 3) at points (n, 3) agree with the outward normals of the convex
    hull of the points (a random subset of at most max_points) at its corners, area-weighted: > 0 when
    they point outward. Whatever was scanned and from wherever, the hull is the surface seen from
    outside: the nose tip, forehead and shoulders lie on it, facing out; points along a scan's rim span
    the hull's back with normals across it, and weigh little."""
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(seed)
    idx = np.arange(len(points)) if len(points) <= max_points else rng.choice(len(points), max_points, replace=False)
    try:
        hull = ConvexHull(points[idx], qhull_options="QJ")  # joggled: always triangles, never a flat error
    except Exception as e:  # qhull raises its own error type (flat or too few points)
        raise FacefitError(f"the scan's points span no volume ({e.__class__.__name__}): give a 3D scan") from None
    tri = points[idx][hull.simplices]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(n, axis=1)
    n = n / np.maximum(2 * area, 1e-300)[:, None]
    n *= np.sign(np.einsum("ij,ij->i", n, hull.equations[:, :3]))[:, None]  # qhull's outward normals
    return float((area * np.einsum("hkj,hj->h", normals[idx[hull.simplices]], n)).sum())


def winding_points_outward(vertices: np.ndarray, faces: np.ndarray, max_points: int = 20000) -> bool:
    """Whether a mesh's faces (by their winding) point outward: at the faces on its convex hull the
    hull's outward normal and the face normal agree, area-weighted. An open face scan's centroid can
    lie in front of much of its surface (a bust's shoulders), so the centroid is no reference."""
    if len(faces) > max_points:  # a random subset of the faces: the hull of their centres is the same shape
        faces = faces[np.random.default_rng(0).choice(len(faces), max_points, replace=False)]
    return hull_agreement(vertices[faces].mean(1), face_normals(vertices, faces), max_points) >= 0.0


def orient_normals_outward(points: np.ndarray, normals: np.ndarray, max_points: int = 5000,
                           seed: int = 0) -> np.ndarray:
    """Unit normals (n, 3) of an unordered point cloud (points (n, 3)) flipped to point outward. A cloud
    has no winding, and pointing them away from the centroid fails on a bust (the shoulders lie behind it):
    a subset of at most max_points is oriented consistently (Open3D's tangent-plane propagation), its
    sign set by the convex hull (as winding_points_outward), and every point follows its nearest
    oriented neighbour."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    idx = np.arange(len(points)) if len(points) <= max_points else rng.choice(len(points), max_points, replace=False)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[idx]))
    pc.normals = o3d.utility.Vector3dVector(normals[idx])
    try:
        pc.orient_normals_consistent_tangent_plane(10)
        ns = np.asarray(pc.normals)
    except RuntimeError:  # its Delaunay step fails on an exactly flat cloud: one direction then
        ns = normals[idx] * np.where(normals[idx] @ np.linalg.svd(normals[idx], full_matrices=False)[2][0] < 0,
                                     -1.0, 1.0)[:, None]
    if hull_agreement(points[idx], ns, len(idx)) < 0.0:
        ns = -ns
    _, j = cKDTree(points[idx]).query(points)
    return np.where((np.einsum("ij,ij->i", normals, ns[j]) < 0)[:, None], -normals, normals)


def sampled_median_edge(vertices: np.ndarray, faces: np.ndarray) -> float:
    """The median length of one edge of every 10th triangle: a scan's sample spacing, without
    measuring every edge (cleanup.median_edge_length does, for its report)."""
    e = vertices[faces[::10, 0]] - vertices[faces[::10, 1]]
    return float(np.median(np.linalg.norm(e, axis=1)))


def smoothed_face_normals(vertices: np.ndarray, faces: np.ndarray, scale_mm: float,
                          max_iterations: int = 25, edge_mm: float | None = None) -> np.ndarray:
    """(m, 3) unit face normals (by the winding) averaged over about scale_mm of surface: on a dense,
    noisy scan (0.3 mm samples, 0.3 mm range noise) a triangle's own normal is noise. Area-weighted
    vertex normals are averaged vertex -> face -> vertex (scale / median edge)^2 times (a random
    walk's reach grows with the square root), at most max_iterations; then each face takes its
    corners' mean. edge_mm: the median edge, when the caller has it (sampled_median_edge)."""
    import scipy.sparse as sp

    fn = face_normals(vertices, faces, unit=False)
    edge_mm = sampled_median_edge(vertices, faces) if edge_mm is None else edge_mm
    k = int(min(max_iterations, round((scale_mm / max(edge_mm, 1e-9)) ** 2)))
    if k == 0:
        return fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    F = sp.csr_matrix((np.ones(faces.size), (np.repeat(np.arange(len(faces)), 3), faces.ravel())),
                      shape=(len(faces), len(vertices)))
    vn = F.T @ fn
    for _ in range(k):
        vn = F.T @ (F @ vn)
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
    out = F @ vn
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)
