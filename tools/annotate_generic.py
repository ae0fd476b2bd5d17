#!/usr/bin/env python
"""Derive the generic head's annotations from the MakeHuman mesh geometry and write facefit/data/*.json.

    FACEFIT_HOME=... python tools/annotate_generic.py [--out facefit/data] [--figures docs/figures]

Deterministic: every index comes from a geometric rule on the MakeHuman base mesh (midline profile,
eyelash helpers for the lid margins, the lips UV mask, extreme points, MakeHuman's per-feature morph
targets for regions and ears). Points are found on the subject's left (x > 0) and mirrored with
MakeHuman's mirror map, so left and right are exact mirrors. The JSON files it writes are the committed
source of truth; this script documents how they were made (see docs/annotations.md).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from facefit import makehuman as mh
from facefit.config import load_config, section
from facefit.generic import DATA_DIR, build_generic_head
from facefit.head_config import AnnotationConfig
from facefit.mesh import vertex_adjacency, vertex_normals

LANDMARK_NAMES = [
    "n", "se", "g", "prn", "sn", "ls", "li", "sto", "sl", "pg", "gn", "v",
    "en_l", "en_r", "ex_l", "ex_r", "ch_l", "ch_r", "al_l", "al_r", "sbal_l", "sbal_r", "mf_l", "mf_r",
    "ps_l", "ps_r", "pi_l", "pi_r", "cph_l", "cph_r", "go_l", "go_r", "t_l", "t_r", "or_l", "or_r",
    "zy_l", "zy_r",
]
EAR_POINT_NAMES = ["sa", "sba", "pra", "pa", "obs", "obi", "t", "tragus", "antitragus", "concha",
                   "crus", "antihelix", "lobule", "helix"]
REGION_FOLDERS = {"eyes": ["eyes", "eyebrows"], "nose": ["nose"], "mouth": ["mouth"], "chin": ["chin"]}


def atomic_write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".json")
    with os.fdopen(fd, "w") as fh:
        json.dump(obj, fh, indent=1)
        fh.write("\n")
    os.replace(tmp, path)


class Annotator:
    """Geometry queries on the generic head (head-vertex indices); results are mapped to base indices at the end."""

    def __init__(self, cfg: AnnotationConfig):
        self.cfg = cfg
        self.head = build_generic_head()
        self.V = self.head.vertices
        self.F = self.head.faces
        self.base = self.head.base_index
        self.mirror_base = mh.mirror_map()
        lut = np.full(len(self.mirror_base), -1, np.int64)
        lut[self.base[self.base >= 0]] = np.nonzero(self.base >= 0)[0]
        self.lut = lut
        # head-vertex mirror partner
        self.mirror = lut[self.mirror_base[np.maximum(self.base, 0)]]
        self.midline = np.nonzero(self.mirror == np.arange(len(self.V)))[0]
        self.front_visible = self._visible(np.array([0.0, 0.0, 1.0]))
        self.tree = cKDTree(self.V)

    # ---- helpers -------------------------------------------------------------------------
    def _scene(self):
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(self.V.astype(np.float32), self.F.astype(np.uint32))
        return scene

    def _visible(self, d: np.ndarray, tol: float = 0.5) -> np.ndarray:
        """(n,) bool: vertex is the first hit of a ray coming towards it from direction d."""
        import open3d as o3d

        far = 1000.0
        origins = self.V + d * far
        rays = np.concatenate([origins, np.broadcast_to(-d, origins.shape)], 1).astype(np.float32)
        t = self._scene().cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return np.abs(t - far) < tol

    def cast(self, origins: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Nearest head vertex to the first surface hit of rays from origins (k, 3) along -d."""
        import open3d as o3d

        o = np.asarray(origins, np.float64).reshape(-1, 3) + d * 1000.0
        rays = np.concatenate([o, np.broadcast_to(-d, o.shape)], 1).astype(np.float32)
        t = self._scene().cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        hit = o - d * t[:, None]
        return self.tree.query(hit)[1]

    def front(self, x: float, y: float) -> int:
        return int(self.cast(np.array([[x, y, 0.0]]), np.array([0.0, 0.0, 1.0]))[0])

    def influence(self, folders: list[str], side: str | None = None) -> np.ndarray:
        """(n_head,) max over the folders' targets of |delta| / max |delta| (how much the feature moves a vertex)."""
        out = np.zeros(len(self.mirror_base))
        for folder in folders:
            for name in mh.list_targets(folder):
                stem = name.split("/")[-1]
                if side and stem[:2] in ("l-", "r-") and not stem.startswith(side + "-"):
                    continue
                idx, delta = mh.load_target(name)
                if not len(idx):
                    continue
                n = np.linalg.norm(delta, axis=1)
                np.maximum.at(out, idx, n / n.max())
        res = np.zeros(len(self.V))
        ok = self.base >= 0
        res[ok] = out[self.base[ok]]
        return res

    def components(self, mask: np.ndarray) -> np.ndarray:
        """(n,) component label of the mesh graph induced on mask (-1 outside)."""
        A = vertex_adjacency(len(self.V), self.F)
        idx = np.nonzero(mask)[0]
        sub = A[idx][:, idx]
        lab = np.full(len(self.V), -1)
        lab[idx] = connected_components(sub, directed=False)[1]
        return lab

    # ---- profile and face --------------------------------------------------------------------
    def profile(self) -> dict[str, int]:
        """Midline landmarks from the frontal profile (midline vertices seen from the front), by y and z rules."""
        V = self.V
        y, z = V[:, 1], V[:, 2]
        mid = self.midline[self.front_visible[self.midline]]
        face = mid[z[mid] > 60.0]  # the frontal profile, not the skull or neck behind

        def pick(lo, hi, key):  # visible midline vertex with lo < y < hi maximising key
            s = face[(y[face] > lo) & (y[face] < hi)]
            return int(s[np.argmax(key(s))])

        def deepest(a, b):  # vertex furthest behind the chord a-b in the profile (y, z)
            s = face[(y[face] < max(y[a], y[b])) & (y[face] > min(y[a], y[b]))]
            zc = z[a] + (y[s] - y[a]) * (z[b] - z[a]) / (y[b] - y[a])
            return int(s[np.argmin(z[s] - zc)])

        p = {"v": int(self.midline[y[self.midline].argmax()])}
        p["prn"] = prn = int(face[z[face].argmax()])
        # se: deepest point of the nasal bridge; n a little above it (g needs the brows: see glabella())
        p["se"] = se = pick(y[prn], y[prn] + 60, lambda s: -z[s])
        p["n"] = pick(y[se] + self.cfg.nasion_above_se_mm, y[se] + 40, lambda s: -y[s])
        # ls: most anterior upper-lip point; sn deepest point between prn and ls
        p["ls"] = ls = pick(y[prn] - 35, y[prn] - 12, lambda s: z[s])
        p["sn"] = deepest(prn, ls)
        # the lower lip's front; sto the deepest point between the lips (the slit)
        lip_front = pick(y[ls] - 20, y[ls] - 6, lambda s: z[s])
        p["sto"] = deepest(ls, lip_front)
        # li: the lower vermilion line = lowest midline vertex of the lips mask seen from the front
        lips = self.lips_mask()
        low = face[lips[face] & (y[face] < y[lip_front]) & (y[face] > y[lip_front] - 20)]
        p["li"] = li = int(low[y[low].argmin()])
        p["pg"] = pg = pick(y[li] - 35, y[li] - self.cfg.pogonion_below_li_mm, lambda s: z[s])
        p["sl"] = deepest(li, pg)
        # gn: most anterior-inferior chin point (45 degrees between pg and menton)
        below = face[(y[face] < y[pg]) & (z[face] > z[pg] - 40)]
        p["gn"] = int(below[np.argmax(z[below] - y[below])])
        return p

    def glabella(self, n: int, top_y: float) -> int:
        """g: the most anterior frontal-profile midline vertex between the eyebrows, from a little above the
        nasion n up to a little above top_y (the brows' highest point). The generic forehead has no brow ridge: the
        unbounded "most anterior" point lies high on the forehead."""
        V = self.V
        face = self.midline[self.front_visible[self.midline]]
        face = face[V[face, 2] > 60.0]
        lo = V[n, 1] + self.cfg.glabella_above_n_mm[0]
        hi = min(top_y + self.cfg.glabella_above_brows_mm, V[n, 1] + self.cfg.glabella_above_n_mm[1])
        s = face[(V[face, 1] >= lo) & (V[face, 1] <= hi)]
        if not len(s):  # the window is narrower than the profile's vertex spacing: the vertex nearest to it
            return int(face[np.argmin(np.abs(V[face, 1] - 0.5 * (lo + hi)))])
        return int(s[V[s, 2].argmax()])

    def lid_margins(self) -> tuple[np.ndarray, np.ndarray]:
        """Head vertices on the left upper and lower lid margins (nearest to the eyelash helper roots)."""
        base = mh.load_base_mesh()["vertices"]
        groups = mh.vertex_groups()
        out = []
        for name in ("helper-l-eyelashes-2", "helper-l-eyelashes-1"):  # 2: upper lid, 1: lower lid
            P = base[groups[name]]
            d, j = self.tree.query(P)
            out.append(np.unique(j[d < self.cfg.lash_root_mm]))
        return out[0], out[1]

    def lips_mask(self) -> np.ndarray:
        """(n,) bool: head vertices inside the MakeHuman lips UV mask."""
        mask = mh.texture_mask("lips")
        h, w = mask.shape
        uv = np.zeros((len(self.V), 2))
        cnt = np.zeros(len(self.V))
        for k in range(3):
            np.add.at(uv, self.F[:, k], self.head.face_uv[:, k])
            np.add.at(cnt, self.F[:, k], 1)
        uv /= np.maximum(cnt, 1)[:, None]
        px = np.clip((uv[:, 0] * (w - 1)).round().astype(int), 0, w - 1)
        py = np.clip(((1 - uv[:, 1]) * (h - 1)).round().astype(int), 0, h - 1)
        return mask[py, px] > 0.5


def build(cfg: AnnotationConfig) -> tuple[Annotator, dict]:
    A = Annotator(cfg)
    V = A.V
    L: dict[str, int] = A.profile()
    pl: dict[str, int] = {}  # left-side points (head indices); mirrored at the end

    # eyes: lid margins from the eyelash helpers
    upper, lower = A.lid_margins()
    lid = np.union1d(upper, lower)
    en, ex = lid[V[lid, 0].argmin()], lid[V[lid, 0].argmax()]
    pl["en"], pl["ex"] = int(en), int(ex)
    pl["ps"] = int(upper[V[upper, 1].argmax()])
    pl["pi"] = int(lower[V[lower, 1].argmin()])
    eye_w = V[ex, 0] - V[en, 0]
    xm = 0.5 * (V[en, 0] + V[ex, 0])
    pl["or"] = A.front(xm, V[pl["pi"], 1] - cfg.orbitale_below_pi * eye_w)
    pl["mf"] = A.front(cfg.mf_x_of_en * V[en, 0], V[en, 1] + cfg.mf_above_en_mm)

    def lid_point(lidv, frac):
        x = V[en, 0] + frac * eye_w
        return int(lidv[np.abs(V[lidv, 0] - x).argmin()])

    eye = [int(en)] + [lid_point(upper, f) for f in (0.25, 0.5, 0.75)] + [int(ex)] + \
          [lid_point(lower, f) for f in (0.75, 0.5, 0.25)]

    # nose: lateral-most point of the nose region is the ala
    # nose: the ala is where the flaring target pushes most; subalare the lowest point of the alar base
    idx, delta = mh.load_target(cfg.alar_target)
    flare = np.zeros(len(A.mirror_base))
    flare[idx] = np.linalg.norm(delta, axis=1)
    flare = flare[np.maximum(A.base, 0)] * (A.base >= 0) * (V[:, 0] > 0) * A.front_visible
    pl["al"] = int(flare.argmax())
    alar = np.nonzero(flare > cfg.alar_base_fraction * flare.max())[0]
    alar = alar[(V[alar, 1] < V[pl["al"], 1])]
    pl["sbal"] = int(alar[np.argmin(V[alar, 1] - 0.3 * V[alar, 2])])

    # mouth: lips mask
    lips = np.nonzero(A.lips_mask() & (V[:, 0] >= 0))[0]
    lv = lips[A.front_visible[lips]]
    pl["ch"] = int(lips[V[lips, 0].argmax()])
    ch_x = V[pl["ch"], 0]
    sto_y = V[L["sto"], 1]
    upper_lip = lv[V[lv, 1] > sto_y]
    lower_lip = lv[V[lv, 1] < sto_y]

    def lip_edge(lipv, frac, top):
        x = frac * ch_x
        s = lipv[np.abs(V[lipv, 0] - x) < cfg.lip_slab_mm]
        return int(s[V[s, 1].argmax()] if top else s[V[s, 1].argmin()])

    cph_cands = upper_lip[(V[upper_lip, 0] > 2.0) & (V[upper_lip, 0] < 0.5 * ch_x)]
    pl["cph"] = int(cph_cands[V[cph_cands, 1].argmax()])

    # side of the head: tragion from the ear, zygion, gonion
    idx, delta = mh.load_target(cfg.ear_target)
    n = np.linalg.norm(delta, axis=1)
    ear_mask = np.zeros(len(A.mirror_base), bool)
    ear_mask[idx[n > cfg.ear_threshold * n.max()]] = True
    ear_mask = ear_mask[np.maximum(A.base, 0)] & (A.base >= 0)
    lab = A.components(ear_mask)
    ear = np.nonzero(lab == np.bincount(lab[lab >= 0]).argmax())[0]
    ear_pts = ear_points(A, ear, cfg)
    pl["t"] = ear_pts["t"]
    not_ear = np.ones(len(V), bool)
    not_ear[ear] = False
    # zygion: the widest non-ear point in front of the tragion, in a band at the orbitale's height (the side
    # of the MakeHuman head is nearly vertical from the cheek to the temple, so "widest" alone drifts upwards)
    zy = np.nonzero(not_ear & (V[:, 1] > V[pl["or"], 1] - cfg.zygion_below_or_mm)
                    & (V[:, 1] < V[pl["or"], 1] + cfg.zygion_above_or_mm)
                    & (V[:, 2] > V[pl["t"], 2] + cfg.zygion_front_of_t_mm))[0]
    pl["zy"] = int(zy[V[zy, 0].argmax()])
    # gonion: where the jaw angle's surface faces lateral-inferior-posterior (normal along gonion_normal), among
    # the side-of-jaw vertices between the gnathion and mouth-corner heights, in front of the tragion
    d = np.array(cfg.gonion_normal, np.float64)
    d /= np.linalg.norm(d)
    N = vertex_normals(V, A.F)
    go = np.nonzero(not_ear & (V[:, 0] > 0) & (V[:, 1] > V[L["gn"], 1]) & (V[:, 1] < V[pl["ch"], 1])
                    & (V[:, 2] > V[pl["t"], 2]) & (V[:, 2] < V[pl["t"], 2] + cfg.gonion_max_front_of_t_mm))[0]
    pl["go"] = int(go[np.argmax(N[go] @ d)])

    for k, i in pl.items():
        L[f"{k}_l"] = i
        L[f"{k}_r"] = int(A.mirror[i])

    # feature points (83) ----------------------------------------------------------------------
    fp: dict[str, int] = {}
    groups: dict[str, list[str]] = {}

    # eyebrows: MakeHuman has no brow mask. The eyebrow targets' band gives the brow's medial and lateral ends;
    # the lower contour follows the upper lid's arch brow_above_lid_mm higher (the lid height at the column,
    # clamped to en..ex), the upper contour lies brow_height_mm above it (tall medially, tapering laterally);
    # both are cast from the front, 5 columns
    brow_infl = A.influence(["eyebrows"])
    brow = np.nonzero((brow_infl > cfg.brow_threshold) & (V[:, 0] > 0) & A.front_visible
                      & (V[:, 1] < V[pl["ps"], 1] + cfg.brow_max_above_ps_mm) & (V[:, 1] > V[pl["ps"], 1] + 3))[0]
    bx0, bx1 = np.percentile(V[brow, 0], cfg.brow_percentiles)
    h0, h1 = cfg.brow_height_mm
    lid_x = np.concatenate([[V[en, 0]], V[upper, 0], [V[ex, 0]]])
    lid_y = np.concatenate([[V[en, 1]], V[upper, 1], [V[ex, 1]]])
    o = np.argsort(lid_x)
    top, bot = [], []
    for f in np.linspace(0, 1, 5):
        x = bx0 + f * (bx1 - bx0)
        yb = np.interp(x, lid_x[o], lid_y[o]) + cfg.brow_above_lid_mm
        b = A.front(x, yb)
        t = A.front(x, yb + h0 + f * (h1 - h0))
        if t == b:  # the cast fell back onto the lower contour: take the next vertex up in the column
            col = np.nonzero(A.front_visible & (np.abs(V[:, 0] - x) < cfg.brow_slab_mm) & (V[:, 1] > V[b, 1] + 1))[0]
            t = int(col[V[col, 1].argmin()])
        top.append(int(t))
        bot.append(int(b))
    L["g"] = A.glabella(L["n"], max(V[i, 1] for i in top))
    landmarks = {k: L[k] for k in LANDMARK_NAMES}
    brow_l = top + bot[::-1]
    for side, seq in (("l", brow_l), ("r", [int(A.mirror[i]) for i in brow_l])):
        names = [f"brow_{side}_{k:02d}" for k in range(10)]
        fp.update(zip(names, seq))
        groups[f"brow_{side}"] = names
    for side, seq in (("l", eye), ("r", [int(A.mirror[i]) for i in eye])):
        names = [f"eye_{side}_{k:02d}" for k in range(8)]
        fp.update(zip(names, seq))
        groups[f"eye_{side}"] = names

    # nose: bridge (2 per side), al, sbal, nostril, sn, prn
    br_up = A.front(0.8 * V[pl["mf"], 0], V[L["se"], 1] - 6)
    br_mid = A.front(0.6 * V[pl["mf"], 0], 0.5 * (V[L["se"], 1] + V[L["prn"], 1]))
    nostril = A.front(0.5 * V[pl["sbal"], 0], 0.5 * (V[pl["sbal"], 1] + V[L["sn"], 1]))
    left = [br_up, br_mid, pl["al"], pl["sbal"], nostril]
    nose_seq = [int(A.mirror[i]) for i in left] + [L["sn"]] + left[::-1] + [L["prn"]]
    names = [f"nose_{k:02d}" for k in range(12)]
    fp.update(zip(names, [int(i) for i in nose_seq]))
    groups["nose"] = names[:11]
    groups["nose_tip"] = names[11:]

    # mouth: outer contour 12 (ch_r .. ls .. ch_l .. li ..), inner contour 8
    up1, low1, low2 = lip_edge(upper_lip, 0.7, True), lip_edge(lower_lip, 0.65, False), lip_edge(lower_lip, 0.3, False)
    outer_left_top = [pl["cph"], up1]  # medial -> lateral
    m = lambda seq: [int(A.mirror[i]) for i in seq]  # noqa: E731
    outer = [m([pl["ch"]])[0]] + m(outer_left_top)[::-1] + [L["ls"]] + outer_left_top + [pl["ch"]] + \
        [low1, low2] + [L["li"]] + m([low2, low1])
    # inner: lip vertices nearest the slit line (sto -> ch), above (upper lip) and below
    def inner(frac, top):
        x = frac * ch_x
        y_slit = sto_y + (V[pl["ch"], 1] - sto_y) * frac
        cand = lips[(np.abs(V[lips, 0] - x) < cfg.lip_slab_mm)]
        cand = cand[(V[cand, 1] > y_slit) if top else (V[cand, 1] < y_slit)]
        cand = cand[V[cand, 2] > V[pl["ch"], 2] - 2]
        return int(cand[np.argmin(np.abs(V[cand, 1] - y_slit) - 0.2 * V[cand, 2])])

    in_corner = inner(0.85, True)
    in_up, in_low = inner(0.45, True), inner(0.45, False)
    mid_up = L["sto"]
    mid_low = A.midline[(V[A.midline, 1] < sto_y) & (V[A.midline, 1] > V[L["li"], 1])
                        & (V[A.midline, 2] > V[L["sto"], 2] - 3)]
    mid_low = int(mid_low[np.argmax(V[mid_low, 1])])
    inner_seq = [m([in_corner])[0], m([in_up])[0], mid_up, in_up, in_corner, in_low, mid_low, m([in_low])[0]]
    names = [f"mouth_{k:02d}" for k in range(20)]
    fp.update(zip(names, [int(i) for i in outer + inner_seq]))
    groups["mouth_outer"] = names[:12]
    groups["mouth_inner"] = names[12:]

    # face outline: 15 points, subject's right temple -> chin (gn) -> left temple, by angle around the mouth
    c = np.array([0.0, V[L["sn"], 1]])
    cand = np.nonzero(not_ear & ~np.isin(np.arange(len(V)), A.mirror[ear]) & (V[:, 1] > V[L["gn"], 1] + 0.5)
                      & (V[:, 2] > V[pl["t"], 2] + cfg.outline_front_of_t_mm) & (V[:, 0] >= 0)
                      & (V[:, 0] <= V[pl["zy"], 0]))[0]  # nothing wider than the zygion (the ears are)
    # below the gonion keep only the jaw in front of the line go -> gn (top view), not the neck behind it
    u = (V[L["gn"]] - V[pl["go"]])[[0, 2]]
    w = V[cand][:, [0, 2]] - V[pl["go"]][[0, 2]]
    behind = (u[0] * w[:, 1] - u[1] * w[:, 0]) / np.linalg.norm(u) > cfg.outline_jaw_tolerance_mm
    cand = cand[~(behind & (V[cand, 1] < V[pl["go"], 1] + 10))]
    ang = np.degrees(np.arctan2(V[cand, 1] - c[1], V[cand, 0] - c[0]))
    rad = np.hypot(V[cand, 0] - c[0], V[cand, 1] - c[1])
    left_outline = []
    for a in np.linspace(-90, cfg.outline_top_deg, 8)[1:]:
        s = np.abs(ang - a) < cfg.outline_slab_deg
        left_outline.append(int(cand[s][rad[s].argmax()]))
    outline = m(left_outline)[::-1] + [L["gn"]] + left_outline
    names = [f"outline_{k:02d}" for k in range(15)]
    fp.update(zip(names, [int(i) for i in outline]))
    groups["outline"] = names

    # ear points: left found above, right mirrored
    ears = {f"ear_l_{k}": v for k, v in ear_pts.items()}
    ears.update({f"ear_r_{k}": int(A.mirror[v]) for k, v in ear_pts.items()})
    ear_sets = {"ear_l": sorted(int(i) for i in ear), "ear_r": sorted(int(A.mirror[i]) for i in ear)}

    brow_top = max(V[i, 1] for i in top)
    limits = {  # (lo, hi) box per region and axis (x as |x|), from the landmarks: the paper's Fig. 5 features
        "eyes": {"ax": (None, V[ex, 0] + cfg.eyes_lateral_of_ex_mm),
                 "y": (V[pl["or"], 1] - cfg.eyes_below_or_mm, brow_top + cfg.eyes_above_brow_mm)},
        "chin": {"ax": (None, V[pl["ch"], 0] + cfg.chin_lateral_of_ch_mm),
                 "y": (V[L["gn"], 1] - cfg.chin_below_gn_mm, V[L["sl"], 1] + cfg.chin_above_sl_mm),
                 "z": (V[L["gn"], 2] - cfg.chin_behind_gn_mm, None)},
    }
    regions = build_regions(A, cfg, floor_y=V[L["gn"], 1] - cfg.region_below_gn_mm, limits=limits)
    return A, dict(landmarks=landmarks, feature_points=fp, groups=groups, ear_points=ears, ear_sets=ear_sets,
                   regions=regions)


def ear_points(A: Annotator, ear: np.ndarray, cfg: AnnotationConfig) -> dict[str, int]:
    """14 points of the left ear from extreme points and positions in the ear's side-view box."""
    V = A.V
    P = V[ear]
    out = {}
    # attachment line: ear vertices with a neighbour outside the ear; the free margin is the rest
    adj = vertex_adjacency(len(V), A.F)
    inside = np.zeros(len(V), bool)
    inside[ear] = True
    on_att = np.asarray(adj[ear][:, ~inside].sum(1)).ravel() > 0
    att, free = ear[on_att], ear[~on_att]
    y, z = V[:, 1], V[:, 2]
    out["sa"] = int(free[y[free].argmax()])
    out["sba"] = int(free[y[free].argmin()])
    out["pa"] = int(free[z[free].argmin()])
    out["pra"] = int(att[z[att].argmax()])
    out["obs"] = int(att[np.argmax(y[att] + z[att])])   # upper attachment, anterior-superior
    out["obi"] = int(att[np.argmax(z[att] - y[att])])   # lower attachment of the lobule, anterior-inferior
    lo, hi = P.min(0), P.max(0)
    side = np.array([1.0, 0.0, 0.0])
    for name, (fz, fy) in cfg.ear_box_points.items():
        o = np.array([[hi[0], lo[1] + fy * (hi[1] - lo[1]), lo[2] + fz * (hi[2] - lo[2])]])
        hit = int(A.cast(o, side)[0])
        if not np.isin(hit, ear):  # the ray missed the ear: take the nearest ear vertex in the side view
            q = o[0, 1:]
            hit = int(ear[np.argmin(np.linalg.norm(P[:, 1:] - q, axis=1) - 1e-3 * P[:, 0])])
        out[name] = hit
    return {k: out[k] for k in EAR_POINT_NAMES}


def build_regions(A: Annotator, cfg: AnnotationConfig, floor_y: float, limits: dict | None = None) -> dict[str, list[int]]:
    """eyes / nose / mouth / chin: each vertex goes to the feature whose targets move it most (relative),
    if that exceeds the region's threshold and the vertex is above floor_y (not the neck); a region with limits
    {"ax": (lo, hi) of |x|, "y": (lo, hi)} (None = open) is clipped to that box (the targets also move the
    forehead and the jaw); each region is then reduced to its largest connected piece (eyes: one piece per side)."""
    names = list(REGION_FOLDERS)
    infl = np.stack([A.influence(REGION_FOLDERS[r]) for r in names], 1)
    best = infl.argmax(1)
    thr = np.array([cfg.region_thresholds[r] for r in names])
    strong = (infl > thr).any(1)
    limits = limits or {}
    above_floor = A.V[:, 1] > floor_y
    infl = np.where(infl > thr, infl, 0.0)
    best = infl.argmax(1)
    out = {}
    V = A.V
    for k, r in enumerate(names):
        mask = strong & (best == k)
        if "y" not in limits.get(r, {}):
            mask &= above_floor
        for axis, (lo, hi) in limits.get(r, {}).items():
            c = np.abs(V[:, 0]) if axis == "ax" else V[:, "xyz".index(axis)]
            if lo is not None:
                mask &= c >= lo
            if hi is not None:
                mask &= c <= hi
        if r == "eyes":
            keep = []
            for side in (1, -1):
                ms = mask & (np.sign(V[:, 0]) == side)
                lab = A.components(ms)
                keep.append(np.nonzero(lab == np.bincount(lab[lab >= 0]).argmax())[0])
            idx = np.concatenate(keep)
        else:
            lab = A.components(mask)
            idx = np.nonzero(lab == np.bincount(lab[lab >= 0]).argmax())[0]
        out[r] = sorted(int(i) for i in idx)
    return out


def to_base(A: Annotator, d):
    if isinstance(d, dict):
        return {k: to_base(A, v) for k, v in d.items()}
    if isinstance(d, list):
        return [int(A.base[i]) for i in d]
    return int(A.base[d])


def write(A: Annotator, res: dict, out: Path) -> None:
    src = "derived by tools/annotate_generic.py from the MakeHuman hm08 base mesh (CC0); indices are base-mesh vertices"
    atomic_write_json(out / "landmarks.json", {
        "description": "38 Farkas anthropometric landmarks (lower-case abbreviations, _l/_r = subject's left/right); "
                       + src,
        "base_vertices": to_base(A, res["landmarks"]),
    })
    atomic_write_json(out / "feature_points.json", {
        "description": "83 feature points of the 2D feature mask (BU-3DFE convention: eyebrows 10+10, eyes 8+8, "
                       "nose 12, mouth 20, outline 15); groups give polylines in order; " + src,
        "groups": res["groups"],
        "base_vertices": to_base(A, res["feature_points"]),
    })
    atomic_write_json(out / "ear_points.json", {
        "description": "14 feature points per ear (ear_<side>_<name>) and each ear's vertex set (vertex_sets); " + src,
        "vertex_sets": to_base(A, res["ear_sets"]),
        "base_vertices": to_base(A, res["ear_points"]),
    })
    atomic_write_json(out / "regions.json", {
        "description": "feature regions for the region PCA (disjoint; nose/mouth/chin connected, eyes one "
                       "connected piece per side, eyebrows included); " + src,
        "base_vertices": to_base(A, res["regions"]),
    })


REGION_COLORS = {"eyes": (0.25, 0.45, 0.95), "nose": (0.95, 0.35, 0.25), "mouth": (0.85, 0.2, 0.7),
                 "chin": (0.25, 0.75, 0.35)}


def make_figures(folder: Path) -> list[Path]:
    """Labelled renders of the committed annotations (facefit.render), for docs/annotations.md."""
    from facefit.generic import load_generic_head
    from facefit.render import montage, render, save_png

    head = load_generic_head()
    mesh, V = head.mesh, head.vertices
    out = []
    lm = {k: V[i] for k, i in head.points("landmarks").items()}
    face_c = V[head.points("landmarks")["prn"]] - np.array([0.0, 15.0, 40.0])
    ims = [render(mesh, "front", size=(800, 800), points=lm, labels=True, center=face_c, extent=170),
           render(mesh, "left", size=(800, 800), points=lm, labels=True, center=face_c - [0, 0, 50], extent=230)]
    out.append(save_png(folder / "annotations_landmarks.png", montage(ims, titles=["front", "left profile"])))
    fp = {k: V[i] for k, i in head.points("feature_points").items()}
    colors, names = [], list(fp)
    palette = {"brow": (30, 90, 220), "eye": (20, 160, 60), "nose": (220, 120, 20), "mouth": (210, 30, 30),
               "outline": (130, 30, 170)}
    colors = [palette[n.split("_")[0]] for n in names]
    ims = [render(mesh, "front", size=(800, 800), points=fp, point_colors=colors, labels=True, center=face_c,
                  extent=170),
           render(mesh, "three_quarter", size=(800, 800), points=fp, point_colors=colors, center=face_c, extent=200)]
    out.append(save_png(folder / "annotations_feature_points.png", montage(ims, titles=["front", "three quarter"])))
    fc = np.tile(np.array([0.82, 0.78, 0.74]), (len(head.faces), 1))
    for r, col in REGION_COLORS.items():
        vm = np.zeros(len(V), bool)
        vm[head.region(r)] = True
        fc[vm[head.faces].all(1)] = col
    ims = [render(mesh, "front", size=(600, 600), face_colors=fc, center=face_c, extent=200),
           render(mesh, "left", size=(600, 600), face_colors=fc, center=face_c - [0, 0, 50], extent=240)]
    legend = "blue eyes, red nose, magenta mouth, green chin"
    out.append(save_png(folder / "annotations_regions.png", montage(ims, titles=[legend, "left profile"])))
    ep = head.points("ear_points")
    ims = []
    for side, view in (("l", "left"), ("r", "right")):
        pts = {k[6:]: V[i] for k, i in ep.items() if k.startswith(f"ear_{side}_")}
        lo, hi = head.ear_box(side)
        ims.append(render(mesh, view, size=(600, 600), points=pts, labels=True, center=0.5 * (lo + hi),
                          extent=1.4 * float(np.max(hi - lo))))
    out.append(save_png(folder / "annotations_ears.png", montage(ims, titles=["left ear", "right ear"])))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(DATA_DIR))
    ap.add_argument("--figures", default=None, help="also render the docs figures into this folder")
    ap.add_argument("--figures-only", action="store_true", help="render figures from the committed files")
    args = ap.parse_args(argv)
    if args.figures_only:
        for p in make_figures(Path(args.figures or "docs/figures")):
            print(p, file=sys.stderr)
        return 0
    cfg = section(load_config(), "annotation", AnnotationConfig)
    A, res = build(cfg)
    write(A, res, Path(args.out))
    print(f"wrote {len(res['landmarks'])} landmarks, {len(res['feature_points'])} feature points, "
          f"{len(res['ear_points'])} ear points, regions {[len(v) for v in res['regions'].values()]} to {args.out}",
          file=sys.stderr)
    if args.figures:
        for p in make_figures(Path(args.figures)):
            print(p, file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
