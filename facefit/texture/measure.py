"""Texture quality against simulated ground truth (facefit make-db's DB/truth/<id>/): the true albedo
at points of a head, the scanner's cap and hair masks, PSNR, cap residue and seam steps. Used by
tools/bench_texture.py and the tests."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def albedo_lookup(truth_dir: Path):
    """A function points (k, 3) (scan frame, mm) -> (albedo (k, 3) in 0..1, distance (k,) mm, ok (k,) bool:
    on a face with MakeHuman uv)."""
    import open3d as o3d

    from facefit.generic import load_generic_head
    from facefit.io import read_mesh
    from facefit.io.images import read_image_rgb
    from facefit.texture.binding import sample_image

    head = load_generic_head()
    truth = read_mesh(truth_dir / "head.ply")
    albedo = read_image_rgb(truth_dir / "albedo.png")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(truth.vertices.astype(np.float32), truth.faces.astype(np.uint32))
    has_uv = np.abs(head.face_uv).sum((1, 2)) > 0

    def lookup(points: np.ndarray):
        ans = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        buv = ans["primitive_uvs"].numpy().astype(np.float64)
        bary = np.stack([1 - buv[:, 0] - buv[:, 1], buv[:, 0], buv[:, 1]], 1)
        uv = np.einsum("kc,kcj->kj", bary, head.face_uv[prim])
        d = np.linalg.norm(ans["points"].numpy() - points, axis=1)
        return sample_image(albedo, uv), d, has_uv[prim]

    return lookup


def cap_hair_truth(truth_dir: Path):
    """A function points (k, 3) (scan frame) -> (cap (k,), hair (k,)) bool, the scanner's own masks; and the subject's params."""
    from facefit.mesh import apply_transform
    from facefit.synth import albedo as alb
    from facefit.synth.population import subject_base_vertices

    params = json.loads((truth_dir / "subject.json").read_text())
    T = np.asarray(json.loads((truth_dir / "pose.json").read_text())["scan_from_subject"])
    eyes = alb.eye_centers(subject_base_vertices(params))
    Tinv = np.linalg.inv(T)
    return (lambda P: alb.cap_hair_masks(apply_transform(Tinv, P), eyes, params)), params


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((np.asarray(a) - np.asarray(b)) ** 2))
    return 10.0 * np.log10(1.0 / max(mse, 1e-12))


def psnr_best_gain(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR of colours a (k, 3) against b (k, 3) after the one scalar gain on a that fits b best (least squares)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    g = float((a * b).sum() / max(float((a * a).sum()), 1e-12))
    return psnr(g * a, b)


def ray_distance(c: np.ndarray, ref: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(k,) distance of colours c (k, 3) to the segment l * ref (k, 3) or (3,), l in [lo, hi] (the light range)."""
    ref = np.broadcast_to(ref, c.shape)
    light = np.clip((c * ref).sum(1) / np.maximum((ref * ref).sum(1), 1e-12), lo, hi)
    return np.linalg.norm(c - light[:, None] * ref, axis=1)


def seam_figures(img: np.ndarray, seen: np.ndarray, covered: np.ndarray, band: int = 6,
                 skip: np.ndarray | None = None) -> dict:
    """Colour steps (0..255) across the seen/filled border, beside it, across the u seam and beside
    it. skip (h, w) bool: texels left out (the ears, which have their own texture)."""
    from facefit.texture.fill import _dilate_wrap

    f = img.astype(np.float64)
    H, W = seen.shape
    if skip is not None:
        covered = covered & ~_dilate_wrap(skip, 2)
    # 4-neighbour pairs (right, wrapping; down)
    pairs = []
    for a, b in (((slice(None), slice(None)), (slice(None), np.r_[1:W, 0])),
                 ((slice(0, H - 1), slice(None)), (slice(1, H), slice(None)))):
        pairs.append((f[a], f[b], seen[a], seen[b], covered[a] & covered[b]))
    near = _dilate_wrap(seen, band) & _dilate_wrap(~seen & covered, band)
    steps_x, steps_own = [], []
    for i, (fa, fb, sa, sb, cv) in enumerate(pairs):
        d = np.linalg.norm(fa - fb, axis=-1)
        nr = near[:, :] if i == 0 else near[:H - 1]
        steps_x.append(d[cv & (sa != sb)])
        steps_own.append(d[cv & (sa == sb) & nr])
    across = np.concatenate(steps_x)
    own = np.concatenate(steps_own)
    rows = covered[:, 0] & covered[:, -1]
    seam = np.linalg.norm(f[rows, 0] - f[rows, -1], axis=-1)
    beside = np.concatenate([np.linalg.norm(f[rows, k] - f[rows, k + 1], axis=-1) for k in list(range(1, 6)) + list(range(W - 7, W - 2))])
    return {"border_step": float(across.mean()) if len(across) else float("nan"),
            "border_own": float(own.mean()) if len(own) else float("nan"),
            "seam_step": float(seam.mean()), "seam_own": float(beside.mean())}


def texture_figures(fit, tex, scan, truth_dir: Path, scanner_cfg: dict, tcfg) -> dict:
    """The figures of one cylindrical texture (fill.CylindricalTexture `tex` of `fit`, made from
    `scan`) against the truth in truth_dir: psnr_seen / psnr_scan (dB), cap_residue_pct,
    border_step / border_own (all), border_step_skin / border_own_skin (away from the eyes, nose
    and mouth), seam_step / seam_own (0..255), filled_pct. scanner_cfg: [scanner] (its light range)."""
    from facefit.texture.binding import sample_image
    from facefit.texture.fill import texture_layout

    image = scan.texture
    lo, hi = scanner_cfg["light_ambient"], scanner_cfg["light_ambient"] + scanner_cfg["light_diffuse"]
    layout = texture_layout(tcfg)
    cov = layout.covered
    P = np.einsum("kc,kcj->kj", layout.texel_bary[cov], fit.vertices[fit.faces[layout.texel_face[cov]]])
    colours = tex.image.reshape(-1, 3)[cov].astype(np.float64) / 255.0
    seen = tex.seen.ravel()[cov]
    alb_lookup = albedo_lookup(truth_dir)
    cap_hair, params = cap_hair_truth(truth_dir)
    a, d, has_uv = alb_lookup(P)
    # the eye sockets show the scanned eyeballs, which the albedo (skin) does not hold: left out
    has_uv = has_uv & ~layout.socket[cov]
    cap, hair = cap_hair(P)
    skin_truth = ~cap & ~hair & has_uv & (d <= 2.0)
    sel = seen & skin_truth
    out = {"psnr_seen": psnr(colours[sel], a[sel]), "psnr_seen_gain": psnr_best_gain(colours[sel], a[sel]),
           "seen_texels": int(sel.sum())}
    # the scan's own colours at its skin vertices against the same albedo
    sv = scan.vertices
    pick = np.arange(0, len(sv), max(1, len(sv) // 200000))
    s_col = sample_image(image, scan.uv[pick])
    s_a, s_d, s_uv = alb_lookup(sv[pick])
    s_cap, s_hair = cap_hair(sv[pick])
    s_sel = ~s_cap & ~s_hair & s_uv & (s_d <= 2.0) & (s_col.sum(1) > 0)
    out["psnr_scan"] = psnr(s_col[s_sel], s_a[s_sel])
    out["psnr_scan_gain"] = psnr_best_gain(s_col[s_sel], s_a[s_sel])
    # cap / hair residue over all covered texels
    e_skin = ray_distance(colours, a, lo, hi)
    e_cap = ray_distance(colours, np.asarray(params["cap_color"]), lo, hi)
    e_hair = ray_distance(colours, np.asarray(params["hair_color"]), lo, hi)
    resid = has_uv & (np.minimum(e_cap, e_hair) < e_skin)
    out["cap_residue_pct"] = 100.0 * float(resid.sum()) / float(has_uv.sum())
    from facefit.generic import load_generic_head
    from facefit.texture.fill import ear_faces

    head = load_generic_head()
    tface = layout.texel_face[cov]
    skip = np.zeros(cov.shape, bool)
    skip[np.flatnonzero(cov)[~has_uv | ear_faces(head)[tface]]] = True
    skip = skip.reshape(tex.seen.shape)
    out.update(seam_figures(tex.image, tex.seen, tex.covered, skip=skip))
    # the border away from the eyes, nose and mouth, whose unscanned holes (the eye openings,
    # nostrils, the lips' line) sit inside real edges of the face
    feature = np.zeros(head.n_vertices, bool)
    for name in ("eyes", "nose", "mouth"):
        feature[head.region(name)] = True
    feat = np.zeros(cov.shape, bool)
    feat[np.flatnonzero(cov)[feature[head.faces].any(1)[tface]]] = True
    skin_only = seam_figures(tex.image, tex.seen, tex.covered, skip=skip | feat.reshape(skip.shape))
    out["border_step_skin"], out["border_own_skin"] = skin_only["border_step"], skin_only["border_own"]
    out["filled_pct"] = 100.0 * float((~seen).sum()) / float(len(seen))
    return out
