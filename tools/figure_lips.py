#!/usr/bin/env python
"""Figure and figures: where the simulated lips' colour border lies against the annotated ls, li, ch and
the lip's geometric crest, on the base head and a few generated subjects.

Each panel is the mouth seen from the front (the scanner's skin surface, a 0.1 mm depth map), shaded,
with the vertical-profile curvature over it (red convex, blue concave: the upper lip's crest is the
red band), MakeHuman's lips mask at 0.625 (green: the middle of the former colour ramp), the
simulation's lip colour border (yellow: lip_weight 0.5 with the configured [synth] lip_region) and the
annotated ls, li, ch (magenta) and sto (cyan). Printed: the border's distance from ls, li, ch for
both lip regions, and, on the midline, the crest's height against ls.

    python tools/figure_lips.py --out docs/figures/lips_vermilion.png

With --scans BEFORE_DB AFTER_DB (two databases of `facefit make-db`, made before and after the
simulation's change, e.g. bench_ood.py's WORK/db_id), a second figure (--scans-out) shows scan
--scan of each from the front as the colour detector sees it (register/evidence.py's frontal image,
the truth head as the prior): the mouth and the left eye, the truth ls, li, ch, en, ex (magenta) and
the detections (yellow; before: the detector without mouth_holes_join and eye_redness).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def panel(V: np.ndarray, cfg, title: str, lm: dict[str, int], scale: float = 10.0) -> tuple[np.ndarray, dict]:
    """(h, w, 3) uint8 picture of the mouth of base-mesh vertices V (19158, 3), and the midline figures."""
    import cv2
    from scipy.ndimage import gaussian_filter

    from facefit.synth.albedo import sample_mask
    from facefit.synth.vermilion import frontal_depth_map, lip_weight, profile_curvature

    step = 0.1
    sto = V[lm["sto"]]
    xs, ys, Z, UV, _ = frontal_depth_map(V, np.array([0.0, sto[1], sto[2]]), 30.0, 14.0, step)
    ok = np.isfinite(UV[..., 0])
    M = np.full(Z.shape, np.nan)
    M[ok] = sample_mask("lips", UV[ok])
    W = np.full(Z.shape, np.nan)
    W[ok] = lip_weight(UV[ok], cfg)
    kv = profile_curvature(Z, step, cfg.lip_ridge_sigma_mm)
    zf = gaussian_filter(np.where(np.isfinite(Z), Z, np.nanmin(Z)), 0.6 / step)
    gy, gx = np.gradient(zf, step)
    n = np.stack([-gx, -gy, np.ones_like(gx)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    light = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    img = np.repeat((0.3 + 0.7 * np.clip(n @ light, 0, 1))[..., None], 3, -1)
    c = np.clip(kv / 0.5, -1, 1)
    tint = np.zeros_like(img)
    tint[..., 0], tint[..., 2] = np.clip(c, 0, 1), np.clip(-c, 0, 1)
    a = 0.7 * np.abs(c)[..., None]
    img = img * (1 - a) + a * tint

    def edge(F: np.ndarray, level: float) -> np.ndarray:
        Fz = np.nan_to_num(F, nan=-1.0)
        e = np.zeros(F.shape, bool)
        e[:-1] |= (Fz[:-1] - level) * (Fz[1:] - level) < 0
        e[:, :-1] |= (Fz[:, :-1] - level) * (Fz[:, 1:] - level) < 0
        return e

    img[edge(M, 0.625)] = (0.0, 0.8, 0.0)
    img[edge(W, 0.5)] = (1.0, 0.8, 0.0)
    f = scale * step
    rgb = cv2.resize((img[::-1] * 255).astype(np.uint8), None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    for k in ("ls", "li", "ch_l", "ch_r", "sto"):
        p = V[lm[k]]
        xy = (int(round((p[0] - xs[0]) * scale)), int(round((ys[-1] - p[1]) * scale)))
        cv2.circle(bgr, xy, 5, (255, 0, 255) if k != "sto" else (255, 255, 0), 2, cv2.LINE_AA)
    cv2.putText(bgr, title, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    # the midline: the crest (most convex point of the upper lip, 1.5 mm clear of the slit) against ls
    c0 = int(np.argmin(np.abs(xs)))
    up = np.flatnonzero((ys > sto[1] + 1.5) & (ys < sto[1] + 14) & np.isfinite(Z[:, c0]))
    crest = ys[up[np.argmax(kv[up, c0])]]
    front = ys[up[np.argmax(Z[up, c0])]]
    return bgr[..., ::-1].copy(), {"crest_minus_ls": crest - V[lm["ls"], 1], "front_minus_ls": front - V[lm["ls"], 1]}


def scan_windows(db: Path, scan_id: str, ecfg) -> tuple[list[np.ndarray], dict[str, float]]:
    """The mouth and left-eye windows of a simulated scan (the detector's frontal image, the truth head
    as the prior) with the truth (magenta) and detected (yellow) points, and the detections' errors."""
    import json

    import cv2

    from facefit.generic import load_generic_head
    from facefit.io import read_mesh, read_scan
    from facefit.mesh import apply_transform
    from facefit.register.evidence import colour_features, frontal_image

    head = load_generic_head()
    lm = head.points("landmarks")
    scan, _ = read_scan(db / "scans" / scan_id / "scan.obj", units="mm")
    T = np.array(json.loads((db / "truth" / scan_id / "pose.json").read_text())["scan_from_subject"])
    Tinv = np.linalg.inv(T)
    V = apply_transform(Tinv, scan.vertices)
    H = apply_transform(Tinv, read_mesh(db / "truth" / scan_id / "head.ply").vertices)
    names = ("en_l", "en_r", "ex_l", "ex_r", "ch_l", "ch_r", "ls", "li")
    truth = {n: H[lm[n]] for n in names}
    dets, _ = colour_features(V, scan.faces, scan.uv, scan.texture, truth, ecfg)
    found = {d.name: d.point for d in dets if d.point is not None}
    tiles = []
    for group, margin in ((("ch_l", "ch_r", "ls", "li"), 4.0), (("en_l", "ex_l"), 4.0)):
        Q = np.array([truth[n] for n in group])
        half = (Q.max(0) - Q.min(0)) / 2 + margin
        img = frontal_image(V, scan.faces, scan.uv, scan.texture, (Q.min(0) + Q.max(0)) / 2, float(half[0]),
                            float(half[1]), 0.1)
        im = np.ascontiguousarray((img.rgb * 255).astype(np.uint8))
        im = cv2.resize(im, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
        for n in group:
            for pts, colour in ((truth, (255, 0, 255)), (found, (255, 220, 0))):
                if n in pts:
                    r, c = img.pixel(pts[n][None])[0]
                    cv2.circle(im, (int(round(2 * c)), int(round(2 * r))), 6, colour, 2, cv2.LINE_AA)
        tiles.append(im)
    err = {n: float(np.linalg.norm(found[n] - truth[n])) for n in names if n in found}
    return tiles, err


def main(argv=None) -> int:
    from facefit import makehuman as mh
    from facefit.config import load_config, section
    from facefit.generic import load_generic_head
    from facefit.render import montage, save_png
    from facefit.synth.config import SynthConfig
    from facefit.synth.population import sample_subject, subject_base_vertices
    from facefit.synth.vermilion import lip_border_offsets

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=REPO / "docs" / "figures" / "lips_vermilion.png")
    p.add_argument("--subjects", type=int, default=3, help="generated subjects (seed 31) besides the base head")
    p.add_argument("--scans", type=Path, nargs=2, metavar=("BEFORE_DB", "AFTER_DB"))
    p.add_argument("--scan", default="s0000")
    p.add_argument("--scans-out", type=Path, default=REPO / "docs" / "figures" / "lips_eyes_detections.png")
    args = p.parse_args(argv)
    if args.scans:
        from facefit.register.config import EvidenceConfig

        ecfg = section(load_config(), "register.evidence", EvidenceConfig)
        before = dataclasses.replace(ecfg, mouth_holes_join=False, eye_redness=0.0, eye_redness_medial=0.0)
        tiles, titles = [], []
        for label, db, c in (("before", args.scans[0], before), ("after", args.scans[1], ecfg)):
            ims, err = scan_windows(db, args.scan, c)
            print(f"{label} {args.scan}: " + ", ".join(f"{k} {v:.2f}" for k, v in err.items()) + " mm from the truth")
            tiles += ims
            titles += [f"{label}: mouth", f"{label}: left eye"]
        # montage wants one tile size: pad each to the largest
        h = max(t.shape[0] for t in tiles)
        w = max(t.shape[1] for t in tiles)
        tiles = [np.pad(t, ((0, h - t.shape[0]), (0, w - t.shape[1]), (0, 0)), constant_values=255) for t in tiles]
        save_png(args.scans_out, montage(tiles, columns=2, titles=titles))
        print(f"figure: {args.scans_out}", file=sys.stderr)
        return 0
    cfg = section(load_config(), "synth", SynthConfig)
    old = dataclasses.replace(cfg, lip_region="makehuman_mask")
    head = load_generic_head()
    lm = {k: int(head.base_index[v]) for k, v in head.points("landmarks").items()}
    sc = load_config()["synth"]
    ood = dict(sc, targets_half="b", free_form_amplitude_mm=[3.0, 8.0])
    heads = [("base head", mh.load_base_mesh()["vertices"])]
    heads += [(f"subject {i} (seed 31)", subject_base_vertices(sample_subject(i, 31, sc), sc)) for i in range(args.subjects)]
    heads += [("OOD subject 0 (seed 31)", subject_base_vertices(sample_subject(0, 31, ood), ood))]
    print("| head | border to ls, li, ch_l, ch_r mm: makehuman_mask | vermilion | crest - ls, most anterior - ls (y, mm) |")
    print("|---|---|---|---|")
    ims = []
    for name, V in heads:
        im, mid = panel(V, cfg, name, lm)
        ims.append(im)
        a, b = lip_border_offsets(V, old), lip_border_offsets(V, cfg)
        fmt = lambda o: ", ".join(f"{o[k]:.2f}" for k in ("ls", "li", "ch_l", "ch_r"))  # noqa: E731
        print(f"| {name} | {fmt(a)} | {fmt(b)} | {mid['crest_minus_ls']:+.1f}, {mid['front_minus_ls']:+.1f} |")
    save_png(args.out, montage(ims, columns=2))
    print(f"figure: {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
