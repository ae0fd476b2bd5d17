"""Registration (paper section 4): rigid alignment of any pose, automatic feature points, RBF warp,
local deformation with unbound hole vertices, the `facefit fit` command and its bad-input errors.

Fixtures are generated with the toolkit: a MakeHuman subject (base mesh + a few targets) in the
generic topology, ray-cast from a cylinder around it (a Cyberware-like range grid with per-vertex
cylindrical uv), with a hole cut into one cheek, in a random pose.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from facefit.mesh import Mesh, apply_transform


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def make_subject(seed: int, n_targets: int = 8) -> np.ndarray:
    """(n_head, 3) mm: a MakeHuman subject (base + random face targets) in the generic topology."""
    from facefit import makehuman as mh
    from facefit.generic import load_generic_head

    rng = np.random.default_rng(seed)
    base = mh.load_base_mesh()["vertices"].copy()
    pool = [t for f in ("nose", "chin", "mouth", "head", "cheek", "forehead", "eyebrows") for t in mh.list_targets(f)
            if "angle" not in t]  # head-angle targets tilt the head: the truth pose would be off
    for name in rng.choice(pool, n_targets, replace=False):
        idx, delta = mh.load_target(str(name))
        base[idx] += rng.uniform(0.3, 1.0) * delta
    return load_generic_head().from_base(base)


def cylinder_scan(vertices: np.ndarray, faces: np.ndarray, n_theta: int = 160, n_height: int = 180,
                  hole: bool = True, max_edge: float = 6.0) -> Mesh:
    """Ray-cast a mesh from a cylinder (axis y through its centre): a triangulated range grid with uv."""
    import open3d as o3d

    c = vertices.mean(0)
    y0, y1 = vertices[:, 1].min() + 5.0, vertices[:, 1].max() - 2.0
    th = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    ys = np.linspace(y0, y1, n_height)
    T, Y = np.meshgrid(th, ys)
    d = np.stack([-np.sin(T), np.zeros_like(T), -np.cos(T)], -1)
    o = np.stack([c[0] + 400 * np.sin(T), Y, c[2] + 400 * np.cos(T)], -1)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(vertices.astype(np.float32), faces.astype(np.uint32))
    t = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], -1).reshape(-1, 6).astype(np.float32)))["t_hit"]
    t = t.numpy().reshape(T.shape)
    P = o + d * t[..., None]
    ok = np.isfinite(t)
    if hole:  # a hole in the subject's left cheek (x > 0, forward, mid height)
        cheek = (P[..., 0] > 35) & (P[..., 0] < 60) & (P[..., 2] > c[2]) & (np.abs(P[..., 1] - (c[1] + 10)) < 12)
        ok &= ~cheek
    idx = np.full(T.shape, -1)
    idx[ok] = np.arange(ok.sum())
    a, b = idx, np.roll(idx, -1, axis=1)  # theta wraps around
    a2, b2 = np.roll(a, -1, axis=0), np.roll(b, -1, axis=0)
    quads = np.stack([a[:-1], a2[:-1], b2[:-1], b[:-1]], -1).reshape(-1, 4)
    tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    tri = tri[(tri >= 0).all(1)]
    V = P[ok]
    e = np.linalg.norm(V[tri] - V[np.roll(tri, 1, axis=1)], axis=2).max(1)
    tri = tri[e < max_edge]  # no triangles across depth jumps
    uv = np.stack([T[ok] / (2 * np.pi), (Y[ok] - y0) / (y1 - y0)], 1)
    return Mesh(V, tri, uv=uv)


def make_case(seed: int, **scan_args):
    """(scan in a random pose, truth head vertices in the scan frame, scan_from_subject 4x4)."""
    from facefit.generic import load_generic_head

    rng = np.random.default_rng(seed)
    head = load_generic_head()
    truth = make_subject(seed)
    scan = cylinder_scan(truth, head.faces, **scan_args)
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = rng.uniform(-300, 300, 3)
    return scan.transformed(T), apply_transform(T, truth), T
