#!/usr/bin/env python3
"""The eyes of synthesised heads (`facefit synthesize --texture`), with the cylinder alone (as before)
and with the eye textures of their source (texture/eyes.py, mean.py), seen from the front.

    python tools/figure_synth_eyes.py --model DB/model --db DB --fit FIT --texture TEX --scan SCAN \
        --set nose.width=36 --out docs/figures/synth_eyes.png

Two rows, front views of the head frame centred between the four eye corners:
* the person (FIT, textured in TEX by `facefit texture`, from SCAN) edited by the --set requests: the
  scan, the edited head with the cylinder alone, with the person's eye textures;
* the average head of the model with the database's mean texture (DB/textures/*): the mean of the
  database's own textured heads rendered the same way (each in its own head frame), the average head
  with the mean cylinder alone, with the mean eye textures.
Printed, over the pixels where the rendered head shows its eye sockets (the openings): for the person,
PSNR (dB, colours 0..1) and the mean colour distance (0..255) of the UNEDITED synthesised head
(`synthesize --start FIT` with no request) against the scan; for the average head, the same against
the mean of the database's renders (what its eyes look like on average from the front: not a truth).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

SIZE = 360
EXTENT_MM = 90.0


def layout_of(mats):
    """(texture.morph.Layout, images) of export.Material's."""
    from facefit.texture.morph import Layout

    n = sum(len(m.faces) for m in mats)
    fuv, fm = np.zeros((n, 3, 2)), np.zeros(n, np.int64)
    for k, m in enumerate(mats):
        fuv[m.faces], fm[m.faces] = m.face_uv, k
    return Layout(fuv, fm, tuple(m.name for m in mats), tuple((m.image.shape[1], m.image.shape[0]) for m in mats)), \
        [m.image for m in mats]


def eye_view(head, vertices):
    """The front view of the head frame between the eye corners: dict(view, up, center)."""
    R = head.head_frame(vertices)[:3, :3]
    lm = head.points("landmarks")
    c = vertices[[lm[n] for n in ("en_l", "ex_l", "en_r", "ex_r")]].mean(0)
    return {"view": R[2], "up": R[1], "center": c}


def render_head(vertices, faces, mats, v):
    from facefit.texture.morph import render_textured

    lay, imgs = layout_of(mats)
    return render_textured(vertices, faces, lay, imgs, v["view"], SIZE, v["center"], EXTENT_MM, up=v["up"])


def opening_mask(head, vertices, v):
    """(SIZE, SIZE) bool: the pixels where the head shows its eye sockets (texture.fill.socket_faces)."""
    from facefit.mesh import Mesh
    from facefit.render import render
    from facefit.texture.fill import socket_faces

    sock = np.zeros((len(head.faces), 3))
    sock[socket_faces(head)] = 1.0
    return render(Mesh(vertices, head.faces), face_colors=sock, view=v["view"], up=v["up"], center=v["center"],
                  extent=EXTENT_MM, size=(SIZE, SIZE)).mean(2) > 100


def compare(img, ref, mask) -> str:
    d = (img[mask].astype(np.float64) - ref[mask]) / 255.0
    psnr = -10.0 * np.log10(max(float((d ** 2).mean()), 1e-12))
    dist = float(np.linalg.norm(d * 255.0, axis=1).mean())
    return f"PSNR {psnr:.2f} dB, mean colour distance {dist:.1f} over {int(mask.sum())} opening pixels"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for a in ("--model", "--db", "--fit", "--texture", "--scan", "--out"):
        p.add_argument(a, required=True)
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    args = p.parse_args(argv)

    from facefit.generic import load_generic_head
    from facefit.io import read_scan
    from facefit.model.heads import read_head
    from facefit.model.shape_model import ShapeModel
    from facefit.model.synthesize_cmd import parse_sets
    from facefit.pipeline.layout import DatabaseLayout
    from facefit.register.fit import FitResult
    from facefit.render import montage, render, save_png
    from facefit.texture.head import head_images_materials, texture_config
    from facefit.texture.mean import HeadImages, database_mean_images, mean_head_images

    head = load_generic_head()
    tc = texture_config()
    model = ShapeModel.load(args.model)
    n_faces = len(head.faces)

    def variants(images: HeadImages) -> dict:
        return {"cylinder only": head_images_materials(HeadImages(images.skin), n_faces, tc),
                "eye textures": head_images_materials(images, n_faces, tc)}

    tiles, titles = [], []
    # the person, edited from its fit, with its own images
    start = read_head(args.fit)
    fit = FitResult.load(args.fit)
    scan, _ = read_scan(args.scan, units=(fit.report.get("scan") or {}).get("units", "auto"))
    person = variants(mean_head_images([args.texture]))
    requests = model.check_request(parse_sets(args.set))
    for asked in ({}, requests):
        syn = model.synthesize(asked, start.model_vertices)
        V = start.own_displaced(syn.vertices - syn.start)  # the scan's frame, as synthesize writes it
        v = eye_view(head, V)
        if not asked:
            ref, mask = render(scan, mode="color", smooth=True, extent=EXTENT_MM, size=(SIZE, SIZE), **v), \
                opening_mask(head, V, v)
            for name, mats in person.items():
                print(f"{Path(args.fit).name} unedited, {name}, against the scan: "
                      f"{compare(render_head(V, head.faces, mats, v), ref, mask)}")
            continue
        tiles.append(ref)
        titles.append("scan")
        for name, mats in person.items():
            tiles.append(render_head(V, head.faces, mats, v))
            titles.append(f"edited, {name}")
    # the average head with the database's mean images, against the mean of the database's renders
    layout = DatabaseLayout(args.db)
    renders = []
    for tex in sorted(q for q in layout.textures.iterdir() if q.is_dir()):
        fv = FitResult.load(layout.fits / tex.name).vertices
        mats = head_images_materials(mean_head_images([tex]), n_faces, tc)
        renders.append(render_head(fv, head.faces, mats, eye_view(head, fv)).astype(np.float64))
    ref = (np.mean(renders, 0) + 0.5).astype(np.uint8)
    V = model.synthesize({}, None).vertices
    v = eye_view(head, V)
    mask = opening_mask(head, V, v)
    tiles.append(ref)
    titles.append(f"mean of {len(renders)} renders")
    for name, mats in variants(database_mean_images(args.db)).items():
        img = render_head(V, head.faces, mats, v)
        print(f"average head, mean texture, {name}, against the mean of the database's renders: {compare(img, ref, mask)}")
        tiles.append(img)
        titles.append(f"average head, {name}")
    save_png(args.out, montage(tiles, columns=3, titles=titles))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
