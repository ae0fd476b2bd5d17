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


def eye_view(head, vertices):
    """The front view of the head frame between the eye corners: dict(view, up, center)."""
    R = head.head_frame(vertices)[:3, :3]
    lm = head.points("landmarks")
    c = vertices[[lm[n] for n in ("en_l", "ex_l", "en_r", "ex_r")]].mean(0)
    return {"view": R[2], "up": R[1], "center": c}


def render_head(vertices, faces, mats, v):
    """(SIZE, SIZE, 3) uint8: the head with its materials from the view v (eye_view)."""
    from facefit.texture.figures import materials_layout
    from facefit.texture.morph import render_textured

    lay, imgs = materials_layout(mats)
    return render_textured(vertices, faces, lay, imgs, v["view"], SIZE, v["center"], EXTENT_MM, up=v["up"])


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
    from facefit.texture.figures import face_pixels, psnr_over
    from facefit.texture.fill import socket_faces
    from facefit.texture.head import head_images_materials, texture_config
    from facefit.texture.mean import HeadImages, database_mean_images, mean_head_images

    head = load_generic_head()
    tc = texture_config()
    model = ShapeModel.load(args.model)
    n_faces = len(head.faces)
    socket = socket_faces(head)

    def compare(img, ref, mask) -> str:
        psnr, dist = psnr_over(img, ref, mask)
        return f"PSNR {psnr:.2f} dB, mean colour distance {dist:.1f} over {int(mask.sum())} opening pixels"

    def openings(vertices, v):
        return face_pixels(vertices, head.faces, socket, extent=EXTENT_MM, size=(SIZE, SIZE), **v)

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
            ref = render(scan, mode="color", smooth=True, extent=EXTENT_MM, size=(SIZE, SIZE), **v)
            mask = openings(V, v)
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
    mask = openings(V, v)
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
