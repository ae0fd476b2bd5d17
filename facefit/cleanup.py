"""Scan cleanup: NaN/inf vertices, duplicates, degenerate triangles, spikes across depth jumps,
vertices far from their neighbours, small disconnected pieces, unreferenced vertices.

Each step is a function (arrays in, a keep-mask out) so it can be tested on its own; `clean_scan`
runs them in order, keeps uv / colours / texture consistent, and counts what each removed.
`facefit clean SCAN --out OUT` is the command.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import load_config, section
from .errors import FacefitError
from .mesh import Mesh, connected_components, edges_unique, sorted_runs, take_vertices, triangle_areas
from .register.config import CleanupConfig

# -------------------------------------------------------------------------------------------
# fast helpers: numpy 2's np.unique is hash based and slow on large int arrays (0.8 s for the
# 900k edge keys of a 300k-face scan), and np.unique(axis=0) sorts rows as objects; a stable
# argsort of one 64-bit key per row (radix sort) is 20-40x faster.


# three vertex indices below this make one int64 key (n^3 < 2^63)
_ONE_KEY_MAX_VERTICES = 2_000_000


def _row_hash(a: np.ndarray) -> np.ndarray:
    """(n,) uint64 hash of each row of a (n, k) int or float array (equal rows, equal hashes)."""
    if a.dtype.kind == "f":
        a = a.astype(np.float64) + 0.0  # -0.0 and 0.0 are the same value: give them the same bits
        bits = a.view(np.uint64)
    else:
        bits = a.astype(np.int64).view(np.uint64)
    h = np.full(len(a), np.uint64(0x9E3779B97F4A7C15))
    with np.errstate(over="ignore"):
        for k in range(a.shape[1]):  # a few columns: vectorised over the rows
            x = bits[:, k] ^ (bits[:, k] >> np.uint64(31))
            h = (h ^ x) * np.uint64(0xBF58476D1CE4E5B9)
            h ^= h >> np.uint64(29)
    return h


def unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first, inverse) for the rows of a (n, k) int or float array: first (u,) int the index of each
    distinct row's first occurrence, inverse (n,) int the distinct-row number of each row (so
    first[inverse] maps every row to its first copy)."""
    a = np.ascontiguousarray(a)
    if len(a) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    h = _row_hash(a)
    order = np.argsort(h, kind="stable")
    hs = h[order]
    new = np.ones(len(a), bool)
    new[1:] = hs[1:] != hs[:-1]
    same_hash = ~new[1:]
    if same_hash.any():
        rows = a[order]
        differs = (rows[1:][same_hash] != rows[:-1][same_hash]).any(axis=1)
        if differs.any():  # a 64-bit hash collision (practically never): sort the rows themselves
            order = np.lexsort(a.T[::-1])
            rows = a[order]
            new[1:] = (rows[1:] != rows[:-1]).any(axis=1)
    group = np.cumsum(new) - 1
    inverse = np.empty(len(a), np.int64)
    inverse[order] = group
    # both sorts are stable, so each group's rows stay in file order: its first row is the first occurrence
    first = order[new]
    return first, inverse


def triangle_geometry(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(edge lengths (m, 3) float of the edges 0-1, 1-2, 2-0; areas (m,) float) of triangles faces (m, 3)."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    e0, e1, e2 = b - a, c - b, a - c
    L = np.sqrt(np.stack([np.einsum("ij,ij->i", e, e) for e in (e0, e1, e2)], axis=1))
    # |e0 x e2| / 2 written out: np.cross is several times slower on (m, 3) arrays
    cx = e0[:, 1] * e2[:, 2] - e0[:, 2] * e2[:, 1]
    cy = e0[:, 2] * e2[:, 0] - e0[:, 0] * e2[:, 2]
    cz = e0[:, 0] * e2[:, 1] - e0[:, 1] * e2[:, 0]
    return L, 0.5 * np.sqrt(cx * cx + cy * cy + cz * cz)


def face_edge_lengths(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) float: lengths of the edges (0-1, 1-2, 2-0) of each triangle."""
    return triangle_geometry(vertices, faces)[0]


# -------------------------------------------------------------------------------------------
# one function per test: arrays in, masks out


def nonfinite_vertices(vertices: np.ndarray) -> np.ndarray:
    """(n,) bool: vertices with a NaN or infinite coordinate. vertices (n, 3) float."""
    return ~np.isfinite(vertices).all(axis=1)


def duplicate_vertex_map(vertices: np.ndarray, attributes: list[np.ndarray], tol: float = 0.0) -> np.ndarray:
    """(n,) int: for each vertex the index of the first vertex with the same position (within
    `tol`, 0 = exact) and the same attributes (uv, colours: a uv seam is not a duplicate)."""
    pos = vertices if tol <= 0 else np.round(vertices / tol)
    key = np.hstack([pos] + [np.asarray(a, np.float64) for a in attributes])
    first, inverse = unique_rows(key)
    return first[inverse]


def degenerate_triangles(vertices: np.ndarray, faces: np.ndarray, min_area: float,
                         areas: np.ndarray | None = None) -> np.ndarray:
    """(m,) bool: triangles with a repeated corner or area below min_area. faces (m, 3) int;
    areas (m,) float if known."""
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    return repeated | ((triangle_areas(vertices, faces) if areas is None else areas) <= min_area)


def duplicate_triangles(faces: np.ndarray) -> np.ndarray:
    """(m,) bool: triangles over the same three vertices as an earlier one (either orientation)."""
    if len(faces) == 0:
        return np.zeros(0, bool)
    corners = np.sort(faces, axis=1)
    n = int(corners[:, 2].max()) + 1
    if n <= _ONE_KEY_MAX_VERTICES:
        # one exact int64 key per triangle and a stable (radix) sort: each key's first triangle is kept
        # (unique_rows' answer, 5x faster: it hashes the rows and checks them)
        order, starts, _ = sorted_runs((corners[:, 0] * n + corners[:, 1]) * n + corners[:, 2])
        first = order[starts]
    else:
        first, _ = unique_rows(corners)
    dup = np.ones(len(faces), bool)
    dup[first] = False
    return dup


def triangle_max_edge(vertices: np.ndarray, faces: np.ndarray, edge_lengths: np.ndarray | None = None) -> np.ndarray:
    """(m,) float: the longest edge of each triangle. edge_lengths: (m, 3) face_edge_lengths if known."""
    L = face_edge_lengths(vertices, faces) if edge_lengths is None else edge_lengths
    return L.max(axis=1) if len(L) else np.zeros(0)


def median_edge_length(vertices: np.ndarray, faces: np.ndarray, edge_lengths: np.ndarray | None = None) -> float:
    """The median length of the unique edges of faces (m, 3) over vertices (n, 3); 0 without faces.
    With edge_lengths (m, 3) (face_edge_lengths), the median over the triangles' edges instead: an
    inner edge counts twice and a border edge once, the same value on a scan to well under 1 %,
    without sorting the edges (50 ms on a 300k-triangle scan)."""
    if edge_lengths is not None:
        return float(np.median(edge_lengths)) if edge_lengths.size else 0.0
    e = edges_unique(faces)
    if len(e) == 0:
        return 0.0
    return float(np.median(np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)))


def isolated_vertices(vertices: np.ndarray, faces: np.ndarray, max_shortest_edge: float,
                      edge_lengths: np.ndarray | None = None) -> np.ndarray:
    """(n,) bool: vertices whose SHORTEST edge is longer than max_shortest_edge (a lone point
    pulled away from the surface: every edge to it is long). edge_lengths: (m, 3) if known."""
    L = face_edge_lengths(vertices, faces) if edge_lengths is None else edge_lengths
    shortest = np.full(len(vertices), np.inf)
    if len(faces):
        # corner k touches edges k (k -> k+1) and k-1 (k-1 -> k); a shared edge repeats the same
        # length, so the minimum needs no unique edges
        corner_min = np.minimum(L, L[:, [2, 0, 1]])
        np.minimum.at(shortest, faces.ravel(), corner_min.ravel())
    return np.isfinite(shortest) & (shortest > max_shortest_edge)


@dataclass(frozen=True)
class SmallPieces:
    """small_piece_triangles' result: small (m,) bool, the triangles of the pieces to remove; large
    (m,) bool, those of the pieces of at least min_fraction x the largest piece's area (neither small
    nor kept near); pieces, how many pieces are removed; near, how many smaller pieces are kept for
    being near a large one."""

    small: np.ndarray
    large: np.ndarray
    pieces: int
    near: int


def small_piece_triangles(vertices: np.ndarray, faces: np.ndarray, min_fraction: float,
                          areas: np.ndarray | None = None, near_fraction: float | None = None,
                          near_gap: float = 0.0) -> SmallPieces:
    """The triangles of connected pieces whose area is below min_fraction x the largest piece's (and
    of the pieces at least that large), from one labelling of the pieces. areas (m,) float if known.
    near_fraction, near_gap (mm): a piece of at least near_fraction x the largest that comes within
    near_gap of a large piece is kept (a frontal scan sees an ear as a piece of its own, tens of mm
    behind the cheek; floating junk further off goes)."""
    if len(faces) == 0:
        return SmallPieces(np.zeros(0, bool), np.zeros(0, bool), 0, 0)
    component = connected_components(len(vertices), faces)
    label = component[faces[:, 0]]
    area = np.bincount(label, weights=triangle_areas(vertices, faces) if areas is None else areas)
    used = np.bincount(label) > 0  # labels that own a face (isolated vertices have labels too)
    small = area < min_fraction * area.max()
    large = ~small[label]
    kept_near = 0
    if near_fraction is not None and near_gap > 0:
        candidate = small & (area >= near_fraction * area.max())
        if candidate.any():
            big = np.zeros(len(vertices), bool)
            big[faces[large]] = True
            near = np.zeros(len(area), bool)
            for piece in np.flatnonzero(candidate):  # a few pieces: an ear or two, a lock of hair
                mine = np.zeros(len(vertices), bool)
                mine[faces[label == piece]] = True
                near[piece] = comes_within(vertices[mine], vertices[big], near_gap)
            kept_near = int((candidate & near).sum())
            small &= ~(candidate & near)
    return SmallPieces(small[label], large, int(small[used].sum()), kept_near)


# comes_within's quick look: every k-th point of each set, at most this many pairs
_PAIRS_LOOKED_AT = 1 << 20


def comes_within(P: np.ndarray, Q: np.ndarray, gap: float) -> bool:
    """Whether some point of P (m, 3) lies closer than gap to some point of Q (k, 3), decided without
    SciPy in most cases (the scan's reading process does not import it: 0.2 s): a pair of every-k-th
    points closer than gap answers yes; no point of Q in the cells of side gap around P's answers no;
    only between the two is a KD-tree asked."""
    if not len(P) or not len(Q):
        return False
    side = max(1, int(np.sqrt(_PAIRS_LOOKED_AT)))
    p, q = P[:: max(1, len(P) // side)], Q[:: max(1, len(Q) // side)]
    d2 = (p * p).sum(1)[:, None] + (q * q).sum(1)[None, :] - 2.0 * p @ q.T
    i, j = np.unravel_index(np.argmin(d2), d2.shape)
    if np.linalg.norm(p[i] - q[j]) < gap:  # the nearest pair seen, measured directly
        return True
    cell_p = np.floor(P / gap).astype(np.int64)
    cell_q = np.floor(Q / gap).astype(np.int64)
    lo = np.minimum(cell_p.min(0), cell_q.min(0)) - 1
    span = np.maximum(cell_p.max(0), cell_q.max(0)) - lo + 2

    def key(c: np.ndarray) -> np.ndarray:
        c = c - lo
        return (c[:, 0] * span[1] + c[:, 1]) * span[2] + c[:, 2]

    occupied = np.sort(key(cell_q))
    offsets = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
    around = key((cell_p[:, None, :] + offsets[None]).reshape(-1, 3))
    at = np.minimum(np.searchsorted(occupied, around), len(occupied) - 1)
    if not (occupied[at] == around).any():
        return False  # a point within gap lies in one of the 27 cells around
    from scipy.spatial import cKDTree

    d, _ = cKDTree(Q).query(P, distance_upper_bound=gap)
    return bool(np.isfinite(d).any())


def cloud_outliers(points: np.ndarray, neighbors: int, std_ratio: float) -> np.ndarray:
    """(n,) bool: Open3D statistical outliers (mean distance to the k nearest neighbours more
    than std_ratio standard deviations above the average)."""
    import open3d as o3d

    if len(points) <= neighbors:
        return np.zeros(len(points), bool)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, kept = pc.remove_statistical_outlier(nb_neighbors=int(neighbors), std_ratio=float(std_ratio))
    out = np.ones(len(points), bool)
    out[np.asarray(kept, np.int64)] = False
    return out


# -------------------------------------------------------------------------------------------
# applying masks while keeping uv / colours / texture consistent


def keep_vertices(mesh: Mesh, keep: np.ndarray) -> tuple[Mesh, int]:
    """The mesh without the vertices where keep is False and without the faces that used them.
    Returns (mesh, number of faces removed)."""
    keep = np.asarray(keep, bool)
    remap = np.full(mesh.n_vertices, -1, np.int64)
    remap[keep] = np.arange(int(keep.sum()))
    faces = remap[mesh.faces] if len(mesh.faces) else mesh.faces
    ok = (faces >= 0).all(axis=1) if len(faces) else np.zeros(0, bool)
    return take_vertices(mesh, keep, faces[ok]), int((~ok).sum())


def keep_faces(mesh: Mesh, keep: np.ndarray) -> Mesh:
    return mesh.copy(faces=mesh.faces[np.asarray(keep, bool)])


@dataclass(frozen=True)
class CleanedScan:
    """clean_scan's result: the cleaned mesh; large_faces (m,) bool, the faces of its pieces of at least
    min_piece_area_fraction of the largest, or None when that is all of them (or a point cloud): the
    smaller pieces kept near the face (an ear seen apart) serve the fit, but must not decide the scan's
    orientation or take the pose search's nose-tip candidates; report: what each step removed (output)."""

    mesh: Mesh
    large_faces: np.ndarray | None
    report: dict


def cleanup_config(cfg: CleanupConfig | dict | None = None) -> CleanupConfig:
    """The CleanupConfig of cfg: a CleanupConfig as is, a dict of [cleanup] keys over the configuration's
    (unknown keys refused), None the configuration's."""
    if isinstance(cfg, CleanupConfig):
        return cfg
    if cfg is not None and isinstance(cfg.get("cleanup"), dict):
        raise FacefitError("clean_scan takes the [cleanup] section, not the whole config: pass cfg['cleanup']")
    base = load_config()
    return CleanupConfig.from_dict({**base["cleanup"], **(cfg or {})}, "cleanup") if cfg else \
        section(base, "cleanup", CleanupConfig)


def large_piece_faces(mesh: Mesh, min_piece_area_fraction: float) -> np.ndarray | None:
    """(m,) bool: the faces of the mesh's connected pieces of at least min_piece_area_fraction of the
    largest piece's area, or None when that is all of them (or a point cloud, or the fraction is 0)."""
    if mesh.is_point_cloud or not min_piece_area_fraction:
        return None
    large = small_piece_triangles(mesh.vertices, mesh.faces, float(min_piece_area_fraction)).large
    return None if large.all() else large


def clean_for_fit(scan: Mesh, cleanup: bool, cfg: CleanupConfig) -> CleanedScan:
    """The fit's step 1 before its scan surface (register.fit.prepare_scan): the scan cleaned (cleanup
    True; else only its large pieces found), checked to be head-sized in mm (io.units). Light (numpy
    and scipy.sparse): `facefit fit` runs it in the process that reads the scan (io.background)."""
    from .io.units import check_extent_matches
    from .mesh import check_finite

    if cleanup:
        cleaned = clean(scan, cfg)
        check_finite(cleaned.mesh.vertices, "cleaned scan")
    else:
        cleaned = CleanedScan(scan, large_piece_faces(scan, cfg.min_piece_area_fraction), {})
    check_extent_matches(cleaned.mesh.vertices, "mm")
    return cleaned


def clean_scan(mesh: Mesh, cfg: CleanupConfig | dict | None = None) -> tuple[Mesh, dict]:
    """Clean a scan (mm). Returns (mesh, report) where report counts what each step removed.

    mesh: vertices (n, 3) float (may hold NaN/inf), faces (m, 3) int (or none: a point cloud).
    cfg: the [cleanup] section (a CleanupConfig, or a dict of keys over the configuration's).
    """
    result = clean(mesh, cfg)
    return result.mesh, result.report


def clean(mesh: Mesh, cfg: CleanupConfig | dict | None = None) -> CleanedScan:
    """clean_scan's steps, as a CleanedScan (the mesh, its large pieces' faces, the report)."""
    if not isinstance(mesh, Mesh):
        raise FacefitError(f"clean_scan needs a facefit Mesh, got {type(mesh).__name__}")
    cfg = cleanup_config(cfg)
    if mesh.n_vertices == 0:
        raise FacefitError("the scan has no vertices: nothing to clean; give a scan with geometry")
    if len(mesh.faces) and (mesh.faces.min() < 0 or mesh.faces.max() >= mesh.n_vertices):
        raise FacefitError("the scan's faces index missing vertices: the file is corrupt; re-export it")
    report: dict = {"input": {"vertices": mesh.n_vertices, "faces": len(mesh.faces)}, "removed": {}}
    removed = report["removed"]
    is_cloud = mesh.is_point_cloud
    kept_near = 0  # pieces kept for being near a large one (meshes only)
    large = None  # then the faces of the large pieces (CleanedScan.large_faces)

    bad = nonfinite_vertices(mesh.vertices)
    nf = 0
    if bad.any():
        mesh, nf = keep_vertices(mesh, ~bad)
    removed["nonfinite_vertices"] = int(bad.sum())
    removed["nonfinite_faces"] = nf
    if mesh.n_vertices == 0:
        raise FacefitError("every vertex of the scan is NaN or infinite: nothing is left; check the scanner export")

    # duplicate vertices: faces re-pointed to the first copy, the copies become unreferenced
    attrs = [a for a in (mesh.uv, mesh.vertex_colors) if a is not None]
    first = duplicate_vertex_map(mesh.vertices, attrs, float(cfg.duplicate_vertex_tol_mm))
    dup = first != np.arange(mesh.n_vertices)
    removed["duplicate_vertices"] = int(dup.sum())
    if dup.any():
        if not is_cloud:
            mesh = mesh.copy(faces=first[mesh.faces])
        mesh, _ = keep_vertices(mesh, ~dup)  # first copies are kept, so no face is lost

    if is_cloud:
        out = cloud_outliers(mesh.vertices, int(cfg.cloud_outlier_neighbors), float(cfg.cloud_outlier_std_ratio))
        mesh, _ = keep_vertices(mesh, ~out)
        removed["outlier_vertices"] = int(out.sum())
    else:
        # per-triangle edge lengths and areas, computed once and filtered with the faces: every
        # test below reads them
        L, area = triangle_geometry(mesh.vertices, mesh.faces)
        med = median_edge_length(mesh.vertices, mesh.faces, L)
        deg = degenerate_triangles(mesh.vertices, mesh.faces, float(cfg.degenerate_area_rel) * med**2, area)
        if deg.any():
            mesh, L, area = keep_faces(mesh, ~deg), L[~deg], area[~deg]
        removed["degenerate_triangles"] = int(deg.sum())

        dt = duplicate_triangles(mesh.faces)
        if dt.any():
            mesh, L, area = keep_faces(mesh, ~dt), L[~dt], area[~dt]
        removed["duplicate_triangles"] = int(dt.sum())

        if deg.any() or dt.any():  # the edge set changed
            med = median_edge_length(mesh.vertices, mesh.faces, L)
        report["median_edge_mm"] = med
        iso = isolated_vertices(mesh.vertices, mesh.faces, float(cfg.outlier_edge_factor) * med, L)
        nf = 0
        if iso.any():
            face_ok = ~iso[mesh.faces].any(axis=1)
            mesh, nf = keep_vertices(mesh, ~iso)
            L, area = L[face_ok], area[face_ok]  # keep_vertices keeps the surviving faces in order
        removed["outlier_vertices"] = int(iso.sum())
        removed["outlier_faces"] = nf

        spike = triangle_max_edge(mesh.vertices, mesh.faces, L) > float(cfg.spike_edge_factor) * med
        if spike.any():
            mesh, L, area = keep_faces(mesh, ~spike), L[~spike], area[~spike]
        removed["spike_triangles"] = int(spike.sum())

        pieces = small_piece_triangles(mesh.vertices, mesh.faces, float(cfg.min_piece_area_fraction), area,
                                       float(cfg.near_piece_area_fraction), float(cfg.near_piece_gap_mm))
        small = pieces.small
        if small.any():
            mesh = keep_faces(mesh, ~small)
        removed["small_piece_triangles"] = int(small.sum())
        removed["small_pieces"] = pieces.pieces
        report["near_pieces_kept"] = kept_near = pieces.near  # smaller than min_piece_area_fraction, near a large piece
        if kept_near:
            # the pieces kept only for being near a large one: the rest of the scan, without them, is
            # what decides its orientation (keep_faces and the unreferenced vertices' removal below
            # keep the surviving faces in order, and removing whole pieces joins or splits none)
            large = pieces.large[~small]

        used = np.zeros(mesh.n_vertices, bool)
        used[mesh.faces.ravel()] = True
        if not used.all():
            mesh, _ = keep_vertices(mesh, used)
        # vertices emptied by the steps above, duplicates included
        removed["unreferenced_vertices"] = int((~used).sum())
    if mesh.n_vertices == 0 or (not is_cloud and len(mesh.faces) == 0):
        raise FacefitError("cleanup removed the whole scan: loosen the [cleanup] thresholds in the config")
    report["output"] = {"vertices": mesh.n_vertices, "faces": len(mesh.faces)}
    return CleanedScan(mesh, large, report)


def format_report(report: dict) -> str:
    """A few readable lines: input, what was removed (non-zero counts), output."""
    lines = [f"input: {report['input']['vertices']} vertices, {report['input']['faces']} faces"]
    for key, count in report["removed"].items():
        if count:
            lines.append(f"  removed {count} {key.replace('_', ' ')}")
    lines.append(f"output: {report['output']['vertices']} vertices, {report['output']['faces']} faces")
    return "\n".join(lines)


# -------------------------------------------------------------------------------------------
# `facefit clean`
