#!/usr/bin/env python
"""Diagnostic: where the mouth corners' and outer eye corners' bias comes from, stage by stage.

For each scan of a bench_ood database, fitted automatically, per landmark (ch_l, ch_r, ex_l, ex_r, en_l,
en_r, ls, li), the signed error (mm, the subject's head frame: x the subject's left, y up, z forward) of

* prior:   the prior fit's vertex (the points the colour detector starts from);
* det2d:   the detection's x, y in the frontal render against the truth vertex's (the render's frame);
* lift:    the detection's depth against the truth's (the render's frame, z);
* ray:     the scan surface hit by the ray through the truth's x, y, against the truth (what a perfect
           2D detection would lift to);
* used:    the point that pinned the warp (after the join with the geometric evidence);
* warp:    the warped vertex; final: the local fit's vertex;
* oracle:  the detection with the truth as the prior, from the truth pose (the detector's own error).

    python tools/diag_corner_bias.py --db WORK/db_ood --config WORK/ood.toml --limit 24 [--figure out.png]
    python tools/diag_corner_bias.py --db WORK/db_ood --corners s0000,s0001,s0005 --corners-out docs/figures/corner_ends.png

(WORK: a tools/bench_ood.py work folder; the OOD set needs its ood.toml, whose prior is half a's.)
--corners draws, per scan, the mouth's and the outer eye corners' 8 x 6 mm from the front (truth pose,
the truth as the prior): the detector's mask (green), the truth (magenta), the corner with
corner_end_mm = 0 (the extreme pixel, yellow) and with the configured one (cyan).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / "tools"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

NAMES = ("ch_l", "ch_r", "ex_l", "ex_r", "en_l", "en_r", "ls", "li")
STAGES = ("prior", "det2d", "lift", "ray", "used", "warp", "final", "oracle")


def ray_hit(scene, origin_xy: np.ndarray, z0: float, S: np.ndarray) -> np.ndarray:
    """(k, 3) head-frame hits of rays along -z (head frame, from z0) through origin_xy (k, 2) on the
    scan's scene (scan frame, S head -> scan similarity); NaN where none."""
    import open3d as o3d

    k = len(origin_xy)
    o = np.column_stack([origin_xy, np.full(k, z0)])
    d = np.tile([0.0, 0.0, -1.0], (k, 1))
    s = float(np.cbrt(np.linalg.det(S[:3, :3])))
    origins = o @ S[:3, :3].T + S[:3, 3]
    D = d @ (S[:3, :3] / s).T
    t = scene.cast_rays(o3d.core.Tensor(np.column_stack([origins, D]).astype(np.float32)))["t_hit"].numpy() / s
    out = o + t[:, None] * d
    out[~np.isfinite(t)] = np.nan
    return out


def main(argv=None) -> int:
    import facefit.register.evidence as ev
    import facefit.register.fit as fitmod
    from facefit.config import load_config, section
    from facefit.generic import load_generic_head
    from facefit.io import read_landmarks, read_scan
    from facefit.mesh import apply_transform
    from facefit.register.config import EvidenceConfig

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--db", type=Path, required=True)
    p.add_argument("--limit", type=int, default=12)
    p.add_argument("--start", type=int, default=0, help="skip this many scans first")
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--figure", type=Path, default=None)
    p.add_argument("--no-fit", action="store_true", help="the oracle only")
    p.add_argument("--corners", help="comma-separated scan ids: draw their corners (no fits)")
    p.add_argument("--corners-out", type=Path, default=Path("corner_ends.png"))
    args = p.parse_args(argv)
    if args.corners:
        return corners_figure(args.db, args.corners.split(","), args.corners_out, args.config)
    cfg = load_config(args.config) if args.config else load_config()
    ecfg = section(cfg, "register.evidence", EvidenceConfig)
    head = load_generic_head()
    lm = head.points("landmarks")
    scans = sorted((args.db / "scans").iterdir())[args.start: args.start + args.limit]
    rows = {n: {s: [] for s in STAGES} for n in NAMES}
    tiles = []
    for sd in scans:
        sid = sd.name
        scan, _ = read_scan(sd / "scan.obj", units="mm")
        tl, _ = read_landmarks(args.db / "truth" / sid / "landmarks.json")
        tl = {k: np.asarray(v, np.float64) for k, v in tl.items()}
        pose = np.asarray(json.loads((args.db / "truth" / sid / "pose.json").read_text())["scan_from_subject"])
        Rsub = pose[:3, :3] / np.cbrt(np.linalg.det(pose[:3, :3]))
        # the oracle: the truth as the prior, the truth pose as the head frame (the subject frame)
        Hinv = np.linalg.inv(pose)
        Vh = apply_transform(Hinv, scan.vertices)
        prior_t = {n: apply_transform(Hinv, tl[n][None])[0] for n in NAMES}
        dets, img = ev.colour_features(Vh, scan.faces, scan.uv, scan.texture, prior_t, ecfg)
        for d in dets:
            if d.name in rows:
                rows[d.name]["oracle"].append(d.point - prior_t[d.name] if d.point is not None and d.accepted
                                              else np.full(3, np.nan))
        if args.no_fit:
            continue
        cap = {}
        orig_anchors, orig_from_pose = ev.evidence_anchors, fitmod.fit_from_pose

        def anchors_spy(scan_, similarity, base, head_, cfg_, skip=(), scene=None):
            out = orig_anchors(scan_, similarity, base, head_, cfg_, skip, scene)
            cap.update(S=similarity, base=base.copy(), dets=out[2], scene=scene)
            return out

        def pose_spy(*a, **k):
            out = orig_from_pose(*a, **k)
            cap["posefit"] = out
            return out

        ev.evidence_anchors, fitmod.fit_from_pose = anchors_spy, pose_spy
        try:
            res = fitmod.fit_scan(scan, cfg=cfg)
        finally:
            ev.evidence_anchors, fitmod.fit_from_pose = orig_anchors, orig_from_pose
        S = cap["S"]
        Sinv = np.linalg.inv(S)
        pf = cap["posefit"]
        used = pf.evidence.used if pf.evidence is not None else {}
        dmap = {d.name: d for d in cap["dets"]}
        for n in NAMES:
            T = tl[n]
            Th = apply_transform(Sinv, T[None])[0]  # the render's (prior fit's head) frame

            def sub(P):  # scan-frame point -> signed error in the subject's head frame
                return (P - T) @ Rsub

            r = rows[n]
            r["prior"].append(sub(cap["base"][lm[n]]))
            d = dmap.get(n)
            if d is not None and d.point is not None and d.accepted:
                r["det2d"].append(np.r_[d.point[:2] - Th[:2], 0.0])
                r["lift"].append(np.r_[0.0, 0.0, d.point[2] - Th[2]])
            else:
                r["det2d"].append(np.full(3, np.nan))
                r["lift"].append(np.full(3, np.nan))
            hit = ray_hit(cap["scene"], Th[None, :2], Th[2] + 60.0, S)[0]
            r["ray"].append(np.r_[0.0, 0.0, hit[2] - Th[2]])
            r["used"].append(sub(used[n]) if n in used else np.full(3, np.nan))
            r["warp"].append(sub(pf.warp.vertices[lm[n]]))
            r["final"].append(sub(res.vertices[lm[n]]))
        if args.figure is not None and len(tiles) < 8:
            tiles.append(mouth_tile(cap, tl, res, Sinv, lm, head, scan, ecfg, sid))
        print(f"{sid}: " + ", ".join(f"{n} final {np.linalg.norm(rows[n]['final'][-1]):.2f}" for n in NAMES[:4]),
              file=sys.stderr, flush=True)

    print("| landmark | stage | n | mean signed (x, y, z) mm | mean length |")
    print("|---|---|---|---|---|")
    for n in NAMES:
        for s in STAGES:
            A = np.array(rows[n][s]).reshape(-1, 3)
            ok = np.isfinite(A).all(1)
            if not ok.any():
                continue
            m = A[ok].mean(0)
            print(f"| {n} | {s} | {ok.sum()} | ({m[0]:+.2f}, {m[1]:+.2f}, {m[2]:+.2f}) | {np.linalg.norm(A[ok], axis=1).mean():.2f} |")
    if args.json:
        args.json.write_text(json.dumps({n: {s: np.array(v).tolist() for s, v in r.items()} for n, r in rows.items()}))
    if args.figure is not None and tiles:
        from facefit.render import montage, save_png

        save_png(args.figure, montage(tiles, columns=4, titles=[t[1] for t in tiles]) if False else
                 montage([t[0] for t in tiles], columns=4, titles=[t[1] for t in tiles]))
        print(f"wrote {args.figure}", file=sys.stderr)
    return 0


def mouth_tile(cap, tl, res, Sinv, lm, head, scan, ecfg, sid):
    """A frontal render of the mouth (fit's head frame, 0.1 mm): truth magenta, prior cyan, detection
    yellow, final red; holes (no surface) dark blue."""
    import cv2

    from facefit.mesh import apply_transform
    from facefit.register.evidence import frontal_image

    V = apply_transform(Sinv, scan.vertices)
    T = {n: apply_transform(Sinv, tl[n][None])[0] for n in ("ch_l", "ch_r", "ls", "li")}
    c = np.mean(list(T.values()), 0)
    img = frontal_image(V, scan.faces, scan.uv, scan.texture, c, 32.0, 12.0, 0.1)
    im = np.ascontiguousarray((img.rgb * 255).astype(np.uint8))
    im[~img.valid] = (0, 0, 90)
    im = cv2.resize(im, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    dmap = {d.name: d for d in cap["dets"]}
    for n in ("ch_l", "ch_r", "ls", "li"):
        for P, col in ((T[n], (255, 0, 255)), (apply_transform(Sinv, cap["base"][lm[n]][None])[0], (0, 255, 255)),
                       (dmap[n].point if dmap[n].point is not None else None, (255, 255, 0)),
                       (apply_transform(Sinv, res.vertices[lm[n]][None])[0], (255, 0, 0))):
            if P is None:
                continue
            r, cc = img.pixel(P[None])[0] * 2
            cv2.circle(im, (int(round(cc)), int(round(r))), 3, col, 1)
    return im, sid


def corners_figure(db: Path, ids: list[str], out: Path, config: Path | None) -> int:
    """The corners' crops (see the module's docstring) written to out."""
    import dataclasses

    import cv2

    import facefit.register.evidence as ev
    from facefit.config import load_config, section
    from facefit.io import read_landmarks, read_scan
    from facefit.mesh import apply_transform
    from facefit.register.config import EvidenceConfig
    from facefit.render import montage, save_png

    cfg = section(load_config(config) if config else load_config(), "register.evidence", EvidenceConfig)
    comps = []
    orig = ev._component_near

    def spy(mask, seed, max_px):  # the masks the detector keeps (both eyes', then the mouth's)
        c = orig(mask, seed, max_px)
        comps.append(c)
        return c

    tiles, titles, scale, half = [], [], 12, 16
    for sid in ids:
        scan, _ = read_scan(db / "scans" / sid / "scan.obj", units="mm")
        tl, _ = read_landmarks(db / "truth" / sid / "landmarks.json")
        pose = np.asarray(json.loads((db / "truth" / sid / "pose.json").read_text())["scan_from_subject"])
        Hinv = np.linalg.inv(pose)
        V = apply_transform(Hinv, scan.vertices)
        T = {n: apply_transform(Hinv, np.asarray(tl[n])[None])[0] for n in NAMES}
        runs = {}
        for end in (0.0, cfg.corner_end_mm):
            comps.clear()
            ev._component_near = spy
            try:
                dets, _ = ev.colour_features(V, scan.faces, scan.uv, scan.texture, T, dataclasses.replace(cfg, corner_end_mm=end))
            finally:
                ev._component_near = orig
            runs[end] = ({d.name: d.point for d in dets}, list(comps))
        for n, which in (("ch_l", 2), ("ch_r", 2), ("ex_l", 0), ("ex_r", 1)):
            names = ("ch_l", "ch_r", "ls", "li") if n.startswith("ch") else (f"en_{n[-1]}", n)
            Q = np.array([T[m] for m in names])
            margin = np.array([cfg.mouth_margin_mm] * 2) if n.startswith("ch") else np.array([cfg.eye_margin_mm, cfg.eye_height_mm])
            hw = (Q.max(0) - Q.min(0))[:2] / 2 + margin + 2 * cfg.pixel_mm
            img = ev.frontal_image(V, scan.faces, scan.uv, scan.texture, (Q.min(0) + Q.max(0)) / 2, float(hw[0]), float(hw[1]),
                                   float(cfg.pixel_mm), min_z=float(Q[:, 2].min()) - cfg.depth_mm)
            lo = Q.min(0)[:2] - margin
            hi = Q.max(0)[:2] + margin
            rs, cs = ev._window(img, lo, hi)
            mask = np.zeros(img.valid.shape, bool)
            comp = runs[cfg.corner_end_mm][1][which]
            if comp is not None:
                mask[rs, cs] = comp
            r0, c0 = np.round(img.pixel(T[n][None])[0]).astype(int)
            crop = np.ascontiguousarray((img.rgb[r0 - half:r0 + half, c0 - half:c0 + half] * 255).astype(np.uint8))
            im = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
            mm = cv2.resize(mask[r0 - half:r0 + half, c0 - half:c0 + half].astype(np.uint8), None, fx=scale, fy=scale,
                            interpolation=cv2.INTER_NEAREST)
            contours, _ = cv2.findContours(mm, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(im, contours, -1, (0, 255, 0), 1)
            for P, col in ((T[n], (255, 0, 255)), (runs[0.0][0][n], (255, 255, 0)), (runs[cfg.corner_end_mm][0][n], (0, 255, 255))):
                if P is None:
                    continue
                r, c = (img.pixel(P[None])[0] - [r0 - half, c0 - half] + 0.5) * scale
                cv2.circle(im, (int(round(c)), int(round(r))), 7, col, 2)
            tiles.append(im)
            titles.append(f"{sid} {n}")
    save_png(out, montage(tiles, columns=4, titles=titles))
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
