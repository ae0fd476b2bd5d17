"""Hair (and clothing) over the scalp zone of a fit, found from the scan's colour and roughness.

Hair stands off the skull by millimetres to centimetres: a shape prior or a local step that reads it as
the skull grows the skull to the hair's shape. `find_hair` looks at the scan points nearest a fit's
vertices in the scalp zone (the texture stage's: above the brows, the temples, over and behind the ears,
the neck below the chin) and marks a vertex as hair when

* colour (textured scans): the texture stage's own cap and hair test (local.hair_vertices, as
  [register.local] hair_from_colour: texture.binding.bind_to_image, off the forehead's skin statistics)
  fails at that point;
* roughness: the scan's local quadric RMS there (register/roughness.py, at the scan's own spacing) is
  rough_ratio times the face's median and at least rough_min_mm (strands: a millimetre of range noise,
  skin a tenth).

A few majority votes over the mesh then remove specks. Brows, stubble and lips are never tested (not in
the zone). fit.feature_step runs it after the prior's stiff rounds; its rows then weigh prior_weight.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..mesh import vertex_adjacency
from .roughness import local_quadric_rms


@dataclass(frozen=True)
class HairRows:
    """Hair found on a fit: rough (n,) bool the vertices over a rough surface (hair with volume: strands),
    colour (n,) bool those over a colour that is not skin (hair, a cap, clothing; smooth ones may lie on
    the skull), each after the majority votes; roughness_face_mm the face's median quadric RMS (the
    reference; None when too few face points), report (output)."""

    rough: np.ndarray
    colour: np.ndarray
    roughness_face_mm: float | None
    report: dict

    def hair(self, rough_share: float) -> np.ndarray:
        """(n,) bool the vertices taken for hair: the rough ones, and every one of a colour not skin's when at
        least rough_share of those are rough too (the off-skin colour is then hair; a cap is smooth all over)."""
        colour_is_hair = self.rough.any() and (self.colour & self.rough).sum() >= rough_share * self.colour.sum()
        return self.rough | self.colour if colour_is_hair else self.rough.copy()

    def weights(self, rough_weight: float, colour_weight: float, rough_share: float) -> np.ndarray:
        """(n,) factor on the prior's rows: rough_weight on the hair (hair()), colour_weight on the other
        vertices of a colour not skin's (a cap, or hair that is smooth at the scan's spacing), 1 elsewhere."""
        w = np.ones(len(self.rough))
        w[self.colour] = colour_weight
        w[self.hair(rough_share)] = rough_weight
        return w


def majority_smooth(mask: np.ndarray, candidates: np.ndarray, faces: np.ndarray, passes: int) -> np.ndarray:
    """(n,) bool: mask (n,) after `passes` majority votes among each candidate (n,) bool vertex's mesh
    neighbours (faces (m, 3)); vertices outside candidates stay False."""
    out = mask & candidates
    if passes <= 0:
        return out
    A = vertex_adjacency(len(mask), faces)
    deg = np.maximum(np.asarray(A.sum(1)).ravel(), 1)
    for _ in range(passes):
        share = (A @ out.astype(np.float64)) / deg
        out = candidates & np.where(out, share >= 0.25, share > 0.5)
    return out


def find_hair(vertices: np.ndarray, faces: np.ndarray, surface, head, cfg, texture_cfg, tree=None) -> HairRows:
    """Hair over the scalp zone of a fit (vertices (n, 3), scan frame; faces (m, 3) the generic head's) on
    the scan surface (local.ScanSurface). cfg: [register.hair] (HairConfig); texture_cfg: [texture]
    (TextureConfig: the zone and the colour test). tree: a cKDTree over the scan's vertices, if made."""
    from scipy.spatial import cKDTree

    from ..errors import FacefitError
    from ..texture.binding import forehead_vertices, scalp_zone
    from .local import hair_vertices
    from .rigid import inner_face_vertices

    n = len(vertices)
    scan = surface.mesh
    zone = scalp_zone(head, vertices, texture_cfg).contains(vertices)
    fore = forehead_vertices(head, vertices, texture_cfg) & ~zone
    inner = inner_face_vertices(head)
    face = (inner if inner is not None else fore) & ~zone
    look = np.flatnonzero(zone | fore | face)
    c = surface.closest(vertices[look])
    dist = np.full(n, np.inf)
    dist[look] = c["distance"]
    ok = np.zeros(n, bool)
    ok[look] = ~c["border"]
    # a closest point on a hole's rim is still on the hair (its dropouts and broken strands make many holes)
    near = dist <= cfg.reach_mm
    points = np.zeros((n, 3))
    points[look] = c["point"]
    report: dict = {"zone": int(zone.sum()), "near": int((near & zone).sum())}

    # roughness: the zone's closest points against the face's own
    tree = tree if tree is not None else cKDTree(scan.vertices)
    rough = np.zeros(n, bool)
    face_ref = face & ok & (dist <= cfg.face_reach_mm)
    ref = None
    if face_ref.sum() >= 20 and (near & zone).any():
        test = np.flatnonzero(near & zone)
        rms = local_quadric_rms(scan.vertices, np.concatenate([points[face_ref], points[test]]), cfg.neighbours, tree)
        ref = float(np.median(rms[: face_ref.sum()]))
        zr = rms[face_ref.sum():]
        rough[test] = (zr > cfg.rough_ratio * ref) & (zr > cfg.rough_min_mm)
        report["roughness_mm"] = {"face_median": round(ref, 4), "zone_median": round(float(np.median(zr)), 4)}

    # colour: the texture stage's test at those points
    colour = np.zeros(n, bool)
    if cfg.colour and scan.texture is not None and scan.uv is not None and c["uv"] is not None:
        uv = np.full((n, 2), np.nan)
        uv[look] = c["uv"]
        usable = near & ((zone | fore) | (dist <= cfg.face_reach_mm))
        try:
            removed, test = hair_vertices(vertices, faces, uv, usable, scan.texture, texture_cfg, head)
            colour = removed & zone
            report["colour_sample"] = test["forehead_sample"]
        except FacefitError as e:  # no skin to compare with: roughness alone
            report["colour_skipped"] = str(e)
    rough = majority_smooth(rough, zone & near, faces, cfg.smooth_passes)
    if rough.sum() < cfg.min_rough_vertices:  # a cap's rim, an ear's edge, a coarse scan's creases: not hair
        report["rough_ignored"] = int(rough.sum())
        rough[:] = False
    colour = majority_smooth(colour, zone & near, faces, cfg.smooth_passes)
    report.update(rough=int(rough.sum()), colour=int(colour.sum()), colour_only=int((colour & ~rough).sum()))
    return HairRows(rough, colour, ref, report)
