"""The cylindrical texture's pieces on synthetic cases: the seam, the texel lookup's exactness, Eq. 14
propagation, the membrane blend."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from facefit.mesh import Mesh


@pytest.fixture(scope="module")
def cfg(texture_cfg):
    return texture_cfg


def test_cylinder_longitude_and_seam(head, cfg):
    from facefit.texture.cylinder import cylinder_axes, cylindrical_coordinates, cylindrical_face_uv, seam_faces

    fuv = cylindrical_face_uv(head.vertices, head.faces, cfg)
    assert fuv.shape == (len(head.faces), 3, 2)
    lm = head.points("landmarks")
    for name, want in (("prn", 0.5), ("t_l", 0.75), ("t_r", 0.25)):
        f, c = np.argwhere(head.faces == lm[name])[0]
        assert abs(fuv[f, c, 0] % 1.0 - want) < 0.02, name
    # no face spans more than half the longitude: those crossing the back have their own u past 1
    assert not seam_faces(fuv[:, :, 0]).any()
    # away from the axis (the crown, the mouth's inside) a face spans little longitude
    _, _, radius = cylindrical_coordinates(head.vertices, cylinder_axes(head.vertices))
    far = radius[head.faces].min(1) > 55.0
    span = fuv[:, :, 0].max(1) - fuv[:, :, 0].min(1)
    assert far.mean() > 0.8 and span[far].max() < 0.1
    assert fuv[..., 1].min() >= cfg.v_margin - 1e-9 and fuv[..., 1].max() <= 1 - cfg.v_margin + 1e-9
    # the top of the head is at the top of the texture
    f, c = np.argwhere(head.faces == lm["v"])[0]
    assert fuv[f, c, 1] > 0.9


def test_seam_face_rasterised_on_both_edges():
    from facefit.texture.cylinder import rasterize_face_uv

    # one triangle across the seam (u 0.9 .. 1.1) and one ordinary triangle
    fuv = np.array([[[0.9, 0.2], [1.1, 0.2], [1.0, 0.8]],
                    [[0.3, 0.2], [0.5, 0.2], [0.4, 0.8]]])
    face, bary = rasterize_face_uv(fuv, 100, 50)
    img = face.reshape(50, 100)
    assert (img[25, 95:] == 0).all() and (img[25, :5] == 0).all()  # both image edges show the seam face
    assert (img[25, 35:45] == 1).all()
    assert (img[:, 12:28] == -1).all()
    # barycentric coordinates reproduce the texel centres' u (past 1 on the left edge's copy)
    ok = face >= 0
    u = (np.arange(100) + 0.5) / 100
    U = np.tile(u, 50)[ok]
    got = np.einsum("kc,kc->k", bary[ok], fuv[face[ok], :, 0])
    assert np.allclose(np.mod(got, 1.0), U, atol=1e-5)


def _plane_scan(n=41, wrap=False):
    """A flat scan z = 0 over [0, 100]^2 mm with uv = (x, y) / 100 (the u wrap across x = 50 when wrap)."""
    x = np.linspace(0, 100, n)
    X, Y = np.meshgrid(x, x)
    V = np.column_stack([X.ravel(), Y.ravel(), np.zeros(n * n)])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)])
    uv = np.column_stack([V[:, 0] / 100.0, V[:, 1] / 100.0])
    if wrap:
        uv[:, 0] = np.mod(uv[:, 0] + 0.5, 1.0)  # the image's wrap falls at x = 50 (u jumps from ~1 to 0)
        uv[np.isclose(V[:, 0], 50.0), 0] = 0.0
    return Mesh(V, F, uv=uv)


def _gradient_image(h=64, w=96):
    """An image whose colour is a known smooth function of (u, v): r = u, g = v, b = 0.5 (pixel centres)."""
    u = (np.arange(w) + 0.5) / w
    v = 1.0 - (np.arange(h) + 0.5) / h
    U, V = np.meshgrid(u, v)
    img = np.stack([U, V, np.full_like(U, 0.5)], -1)
    return (img * 255 + 0.5).astype(np.uint8)


@pytest.mark.parametrize("wrap", [False, True])
def test_lookup_is_exact_on_a_plane(wrap):
    from facefit.texture.binding import sample_image
    from facefit.texture.fill import ScanLookup

    scan = _plane_scan(wrap=wrap)
    img = _gradient_image()
    lookup = ScanLookup.build(scan, img)
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(2, 98, 500), rng.uniform(2, 98, 500), rng.uniform(-1, 1, 500)])
    N = np.tile([0.0, 0.0, 1.0], (500, 1))
    uv, d = lookup.uv_at(P, N, 3.0)
    want = np.column_stack([P[:, 0] / 100.0, P[:, 1] / 100.0])
    if wrap:
        want[:, 0] = np.mod(want[:, 0] + 0.5, 1.0)
    assert np.allclose(d, np.abs(P[:, 2]), atol=1e-4)
    du = np.abs(uv[:, 0] - want[:, 0])
    assert np.minimum(du, 1.0 - du).max() < 1e-5 and np.abs(uv[:, 1] - want[:, 1]).max() < 1e-5
    # without normals: the closest point, the same answer
    uv2, _ = lookup.uv_at(P)
    du2 = np.abs(uv2[:, 0] - want[:, 0])
    assert np.minimum(du2, 1 - du2).max() < 1e-5
    if not wrap:  # the colour of the bilinear sample: the image's smooth function there (u8 rounding)
        col = sample_image(img, uv)
        inner = (want[:, 0] > 0.02) & (want[:, 0] < 0.98) & (want[:, 1] > 0.02) & (want[:, 1] < 0.98)
        assert np.abs(col[inner, 0] - want[inner, 0]).max() < 2.0 / 255
        assert np.abs(col[inner, 1] - want[inner, 1]).max() < 2.0 / 255


def test_texture_of_the_generic_head_reproduces_its_image(head, cfg):
    """A 'scan' that is the generic head itself, its uv the cylindrical ones: every seen texel must show
    the image's colour at the texel's own (u, v) (the lookup through the scan's triangles is exact)."""
    from facefit.texture.binding import bind_to_image
    from facefit.texture.cylinder import cylinder_axes, cylindrical_coordinates, height_range
    from facefit.texture.fill import ScanLookup, fill_texture, texture_layout

    axes = cylinder_axes(head.vertices)
    u, h, _ = cylindrical_coordinates(head.vertices, axes)
    lo, hi = height_range(head.vertices, axes)
    m = cfg.v_margin
    v = m + (1 - 2 * m) * (h - lo) / (hi - lo)
    W, H = 400, 250
    U, V = np.meshgrid((np.arange(W) + 0.5) / W, 1 - (np.arange(H) + 0.5) / H)
    # a skin-like colour, periodic in u
    pattern = np.stack([0.75 + 0.08 * np.sin(2 * np.pi * U), 0.6 + 0.08 * V, 0.5 + 0.05 * np.cos(4 * np.pi * U)], -1)
    img = (pattern * 255 + 0.5).astype(np.uint8)
    scan = Mesh(head.vertices, head.faces, uv=np.column_stack([u, v]))
    # no shading removal: the pattern varies with longitude, as a light from one side would (the
    # lookup is what this tests; tests/test_delight.py tests the removal)
    tc = replace(cfg, width=W, height=H, sigma_floor=1.0, seen_erosion_texels=0, delight=False)
    bound = np.ones(head.n_vertices, bool)
    b = bind_to_image(head.vertices, head.faces, scan.uv, bound, img, tc, head=head)
    assert not b.removed.any()
    tex = fill_texture(head.vertices, head.faces, b, ScanLookup.build(scan, img), tc, head=head)
    layout = texture_layout(tc)
    assert tex.seen.sum() > 0.9 * layout.covered.sum()
    got = tex.image.astype(float) / 255
    s = tex.seen
    # bilinear sampling of the 400 x 250 image at the texel centres: off by u8 rounding only, except
    # where the texel's face folds over another (the cylinder is not one-to-one under the nose and chin)
    err = np.abs(got[s] - pattern[s]).max(1)
    assert np.quantile(err, 0.98) < 2.5 / 255
    assert np.median(err) < 1.0 / 255


def test_propagation_rounds_follow_eq14():
    from facefit.texture.fill import edge_weights, propagate_colours

    # a path 0 - 1 - 2 - 3 with edges of length 1, 2, 1 (d_max = 2): vertex 0 is known
    V = np.array([[0.0, 0, 0], [1, 0, 0], [3, 0, 0], [4, 0, 0]])
    F = np.array([[0, 1, 1], [1, 2, 2], [2, 3, 3]])  # degenerate 'faces' give the edges
    W = edge_weights(V, F)
    assert np.isclose(W[0, 1], np.cos(0.5 * np.pi / 2)) and W[1, 2] < 1e-3
    C = np.zeros((4, 3))
    C[0] = [1.0, 0.5, 0.25]
    out, have, rounds = propagate_colours(C, np.array([True, False, False, False]), W)
    assert have.all() and list(rounds) == [0, 1, 2, 3]
    assert np.allclose(out, C[0])
    # two known neighbours: the cos-weighted mean
    C2 = np.array([[1.0, 0, 0], [0, 0, 0], [0, 0, 1.0], [0, 0, 0]])
    V2 = np.array([[0.0, 0, 0], [1, 0, 0], [3, 0, 0], [3, 1, 0]])
    W2 = edge_weights(V2, np.array([[0, 1, 1], [1, 2, 2], [2, 3, 3]]))
    out2, _, _ = propagate_colours(C2, np.array([True, False, True, False]), W2)
    w1, w2 = np.cos(1 / 2 * np.pi / 2), np.cos(2 / 2 * np.pi / 2)
    assert np.allclose(out2[1], (w1 * C2[0] + max(w2, 1e-6) * C2[2]) / (w1 + max(w2, 1e-6)))


def test_membrane_meets_the_known_values_and_wraps():
    from facefit.texture.fill import membrane

    H, W = 40, 80
    known = np.zeros((H, W), bool)
    known[:, 20:30] = True  # a band of known texels; the rest, across the wrap, unknown
    vals = np.zeros((H, W, 1))
    vals[:, 20:30, 0] = 1.0
    unknown = ~known
    out = membrane(vals, known, unknown, coarse=4, band=6)
    assert np.allclose(out[:, 20:30, 0], 1.0)
    # unscreened: harmonic with only one band of known values is constant
    assert np.abs(out[..., 0] - 1.0).max() < 1e-3
    # screened: it fades away from the band, symmetric across the wrap
    out2 = membrane(vals, known, unknown, coarse=1, band=6, decay=5.0)
    assert out2[20, 31, 0] > out2[20, 40, 0] > out2[20, 55, 0]
    assert abs(out2[20, 31, 0] - out2[20, 18, 0]) < 0.05
    # across the texture's edge (column 79 next to column 0) the values run on smoothly
    assert abs(out2[20, 0, 0] - out2[20, W - 1, 0]) < 0.05


def test_membrane_on_sizes_the_coarse_grid_does_not_tile():
    from facefit.texture.fill import membrane

    rng = np.random.default_rng(1)
    for H, W in ((37, 90), (41, 81)):
        known = rng.random((H, W)) < 0.05
        vals = np.where(known, 1.0, 0.0)[..., None]
        out = membrane(vals, known, ~known, coarse=4, band=4)
        assert out.shape == (H, W, 1) and np.allclose(out[..., 0], 1.0, atol=1e-3)


def test_texture_for_a_synthesised_head_and_the_mean(head, tmp_path):
    from facefit.texture.export import read_textured_obj
    from facefit.texture.head import texture_for_head
    from facefit.texture.mean import mean_texture

    a = np.full((500, 800, 3), 100, np.uint8)
    b = np.full((500, 800, 3), 200, np.uint8)
    wa, wb = np.ones((500, 800)), np.ones((500, 800))
    wa[:, :400] = 0.25  # b counts more on the left half
    m = mean_texture([a, b], [wa, wb])
    assert m[0, 0, 0] == 180 and m[0, 799, 0] == 150
    V = head.vertices * 1.05  # any head in the generic topology
    mats = texture_for_head(V, m, out_dir=tmp_path)
    assert mats[0].name == "skin" and len(mats[0].faces) == len(head.faces)
    t = read_textured_obj(tmp_path / "head.obj")
    assert np.allclose(t.vertices, V, atol=1e-5) and t.images["skin"].shape == (500, 800, 3)
    with pytest.raises(Exception):
        texture_for_head(V[:10], m)


def test_a_synthesised_head_takes_the_eye_textures_of_its_source(head, cfg, tmp_path):
    """Synthesised heads and the mean texture keep the eyes' own textures (texture/eyes.py): the mean
    of the heads' eye_<side>.png over those that have one, laid on the generic head's eye charts of any
    head in the generic topology (the skin's cylinder elsewhere); `synthesize --texture` reads them; a
    chart of another size is refused, and eye_chart off leaves the eyes to the cylinder."""
    from facefit.errors import FacefitError
    from facefit.model.synthesize_cmd import texture_source
    from facefit.render import save_png
    from facefit.texture.export import read_textured_obj
    from facefit.texture.eyes import eye_charts
    from facefit.texture.head import texture_for_head

    charts = {c.side: c for c in eye_charts(float(cfg.eye_chart_px_per_mm))}
    size = {s: (c.size[1], c.size[0], 3) for s, c in charts.items()}
    heads = tmp_path / "heads"
    for name, level, sides in (("a", 100, ("l", "r")), ("b", 200, ("l",))):  # b's right eye was not seen
        f = heads / name
        f.mkdir(parents=True)
        save_png(f / "head_texture.png", np.full((50, 80, 3), level, np.uint8))
        for s in sides:
            save_png(f / f"eye_{s}.png", np.full(size[s], level + (10 if s == "r" else 0), np.uint8))
    images = texture_source(str(heads))
    assert sorted(images.eyes) == ["l", "r"] and images.skin[0, 0, 0] == 150
    assert (images.eyes["l"] == 150).all() and (images.eyes["r"] == 110).all()
    V = head.vertices * 1.05
    mats = {m.name: m for m in texture_for_head(V, images, out_dir=tmp_path / "out", tc=cfg)}
    assert sorted(mats) == ["eye_l", "eye_r", "skin"]
    for s, c in charts.items():
        assert np.array_equal(mats[f"eye_{s}"].faces, c.faces) and np.allclose(mats[f"eye_{s}"].face_uv, c.face_uv)
    taken = np.concatenate([c.faces for c in charts.values()])
    assert np.array_equal(np.sort(np.concatenate([mats["skin"].faces, taken])), np.arange(len(head.faces)))
    t = read_textured_obj(tmp_path / "out" / "head.obj")
    assert (t.images["eye_l"] == 150).all() and (t.images["eye_r"] == 110).all()
    one = texture_source(str(heads / "a"))  # one person's folder: its own images as they are
    assert (one.eyes["r"] == 110).all() and (one.skin == 100).all()
    assert [m.name for m in texture_for_head(V, one, tc=replace(cfg, eye_chart=False))] == ["skin"]
    with pytest.raises(FacefitError, match="eye_chart_px_per_mm"):
        texture_for_head(V, replace(one, eyes={"l": np.zeros((5, 5, 3), np.uint8)}), tc=cfg)


def test_cap_removal_without_a_bound_forehead(head, cfg):
    """A scan cut off above the brows: the skin statistics come from the cheeks, and a dark 'hair'
    colour on the scalp is still removed while the face's skin stays."""
    from facefit.texture.binding import bind_to_image, forehead_vertices

    uv = np.full((head.n_vertices, 2), 0.25)
    img = np.zeros((8, 8, 3), np.uint8)
    img[:, :4] = (200, 160, 130)  # skin on the image's left half
    img[:, 4:] = (20, 16, 12)     # dark hair on its right half
    from facefit.texture.binding import scalp_zone

    zone = scalp_zone(head, head.vertices, cfg)
    scalp = zone.contains(head.vertices)
    uv[scalp, 0] = 0.75  # the scalp shows hair
    bound = ~forehead_vertices(head, head.vertices, cfg)  # the forehead unbound
    b = bind_to_image(head.vertices, head.faces, uv, bound, img, cfg, head=head)
    assert b.report["forehead"]["sample"].startswith("cheeks")
    assert b.removed[scalp & bound].mean() > 0.95
    assert not b.removed[~scalp].any()


def test_cached_layout_is_the_layout_computed_afresh(head, cfg, tmp_path, monkeypatch):
    """The layout read back memory-mapped from $FACEFIT_HOME/cache is, array for array, the one
    computed from the raster (a small size, so the raster runs here; a damaged cache is remade)."""
    import facefit.texture.fill as fill

    small = replace(cfg, width=120, height=80)
    monkeypatch.setattr("facefit.assets.facefit_home", lambda: tmp_path)
    fill._layout.cache_clear()
    try:
        fresh = fill.texture_layout(small)
        folders = list((tmp_path / "cache").glob("texture_layout_*"))
        assert len(folders) == 1 and all((folders[0] / f"{n}.npy").is_file() for n in fill._LAYOUT_ARRAYS)
        fill._layout.cache_clear()
        cached = fill.texture_layout(small)
        assert isinstance(cached.texel_bary, np.memmap)
        for n in fill._LAYOUT_ARRAYS:
            a, b = getattr(fresh, n), getattr(cached, n)
            assert a.dtype == b.dtype and np.array_equal(a, b), n
        assert fresh.covered.sum() > 0.3 * 120 * 80
        (folders[0] / "nearest.npy").write_bytes(b"not an array")
        fill._layout.cache_clear()
        again = fill.texture_layout(small)
        assert np.array_equal(np.asarray(again.nearest), np.asarray(fresh.nearest))
    finally:
        fill._layout.cache_clear()


def test_interpolate_is_the_barycentric_sum():
    from facefit.texture.fill import interpolate

    rng = np.random.default_rng(3)
    values, corners, bary = rng.normal(size=(50, 3)), rng.integers(0, 50, (200, 3)), rng.random((200, 3))
    assert np.allclose(interpolate(bary, values, corners), np.einsum("kc,kcj->kj", bary, values[corners]), atol=1e-14)


def test_textured_obj_reader_takes_polygons_relative_indices_and_missing_images(tmp_path):
    """The one reader of textured OBJs (export.read_textured_obj, also morph's): a quad is fanned
    into two triangles, negative vt/v indices count back, faces before any usemtl get material "",
    materials follow the .mtl's order, a map_Kd whose image is missing gives no image, and a face
    corner without vt leaves face_uv None."""
    from facefit.io.images import encode_png
    from facefit.texture.export import read_textured_obj

    (tmp_path / "a.png").write_bytes(encode_png(np.full((4, 6, 3), 7, np.uint8)))
    (tmp_path / "m.mtl").write_text("newmtl b\nmap_Kd -s 1 1 1 a.png\nnewmtl a\nmap_Kd missing.png\n")
    obj = ("# units: cm\nmtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
           "f 1/1 2/2 3/3\nusemtl a\nf -4/-4 -3/-3 -2/-2 -1/-1\nusemtl b\nf 1/1 3/3 4/4\n")
    (tmp_path / "h.obj").write_text(obj)
    t = read_textured_obj(tmp_path / "h.obj")
    assert t.units == "cm" and t.faces.tolist() == [[0, 1, 2], [0, 1, 2], [0, 2, 3], [0, 2, 3]]
    assert t.materials == ["b", "a", ""] and t.face_material.tolist() == [2, 1, 1, 0]
    assert set(t.images) == {"b"} and t.images["b"].shape == (4, 6, 3)
    np.testing.assert_allclose(t.face_uv[2], [[0, 0], [1, 1], [0, 1]])
    (tmp_path / "n.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nvt 0 0\nf 1/1 2/1 3\n")
    assert read_textured_obj(tmp_path / "n.obj").face_uv is None
    with pytest.raises(Exception, match="not found"):
        read_textured_obj(tmp_path / "none.obj")


def test_the_image_sampler_wraps_u_and_clamps_v():
    """binding.sample_image, the one sampler (texture, ears, morph): bilinear at the pixel centres, u
    periodic (the first and last columns meet), v clamped (the top row never mixes with the bottom)."""
    from facefit.texture.binding import sample_image

    img = np.zeros((4, 8, 3), np.uint8)
    img[:, 0], img[:, 7] = 200, 100  # first and last columns
    img[0, :, 1], img[3, :, 1] = 240, 40  # top and bottom rows, green
    centre = lambda i, j: ((i + 0.5) / 8, 1 - (j + 0.5) / 4)  # noqa: E731
    u0, v1 = centre(0, 1)
    got = sample_image(img, np.array([[u0, v1], [0.0, v1], [1.0, v1], [-1.0, v1]]))
    assert np.allclose(got[0, 0] * 255, 200, atol=0.5)  # a pixel centre: the pixel
    assert np.allclose(got[1:, 0] * 255, 150, atol=0.6)  # u = 0 = 1 = -1: half way between columns 7 and 0
    top = sample_image(img, np.array([[0.3, 1.0], [0.3, 0.999], [0.3, 0.0]]))
    assert np.allclose(top[:2, 1] * 255, 240, atol=0.5) and np.allclose(top[2, 1] * 255, 40, atol=0.5)
    rng = np.random.default_rng(1)
    im = rng.integers(0, 256, (16, 16, 3)).astype(np.uint8)
    uv = rng.uniform(0.05, 0.95, (200, 2))
    x, y = uv[:, 0] * 16 - 0.5, (1 - uv[:, 1]) * 16 - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    f = im.astype(float)
    want = (f[y0, x0] * (1 - fx) + f[y0, x0 + 1] * fx) * (1 - fy) + (f[y0 + 1, x0] * (1 - fx) + f[y0 + 1, x0 + 1] * fx) * fy
    assert np.abs(sample_image(im, uv) * 255 - want).max() < 0.5 + 255 / 64  # uint8 rounding, 1/32 px weights


def test_read_scan_gives_the_corner_uv_of_an_obj_with_uv_seams(tmp_path):
    """The texture step's per-corner uv (ScanLookup's corner_uv) come from the one read of the scan:
    read_scan's info["corner_uv"], each face corner's vt, where vertices have several (a seam);
    none without seams."""
    from facefit.io import read_scan

    rng = np.random.default_rng(0)
    V = np.column_stack([rng.uniform(-80, 80, (4, 2)), np.zeros(4)])
    seam = ("v " + "\nv ".join(" ".join(f"{x:.3f}" for x in p) for p in V) + "\n"
            "vt 0.1 0.1\nvt 0.9 0.1\nvt 0.9 0.9\nvt 0.1 0.9\nvt 0.5 0.5\n"
            "f 1/1 2/2 3/3\nf 1/5 3/3 4/4\n")  # vertex 1 has vt 1 in one face, vt 5 in the other
    (tmp_path / "s.obj").write_text(seam)
    _, info = read_scan(tmp_path / "s.obj", units="mm", check_size=False)
    assert info["uv_seam_vertices"] == 1
    np.testing.assert_allclose(info["corner_uv"], [[[0.1, 0.1], [0.9, 0.1], [0.9, 0.9]],
                                                   [[0.5, 0.5], [0.9, 0.9], [0.1, 0.9]]])
    (tmp_path / "n.obj").write_text(seam.replace("f 1/5", "f 1/1"))
    _, info = read_scan(tmp_path / "n.obj", units="mm", check_size=False)
    assert info["uv_seam_vertices"] == 0 and "corner_uv" not in info


def test_the_eye_sockets_are_behind_the_eyes_not_the_back_of_the_skull(head):
    """fill.socket_faces: the closed eye sockets, between each eye's corners and behind them (they
    read the scanned eyeballs, bound or not); the back of the skull at the eyes' height and width
    lies behind the eyes too, and is not one (18 of its faces were)."""
    from facefit.texture.fill import socket_faces

    sock = socket_faces(head)
    T = head.head_frame()
    P = head.vertices @ T[:3, :3].T + T[:3, 3]
    C = P[head.faces].mean(1)
    lm = head.points("landmarks")
    assert 200 < sock.sum() < 400
    corners_z = min(P[lm[n], 2] for n in ("en_l", "ex_l", "en_r", "ex_r"))
    assert (C[sock, 2] > corners_z - 45.0).all() and (C[sock, 2] < corners_z).all()
    assert (C[sock, 0] > 0).sum() > 50 and (C[sock, 0] < 0).sum() > 50  # both eyes


def test_the_eyes_textures_show_the_scan_straight_in_front_of_the_sockets(head, cfg):
    """facefit.texture.eyes: each closed eye socket gets its own chart (its frontal projection), and
    each texel the scan's colour straight in front of its point on the socket; on a plane in front
    of the eyes whose colour is a known function of (x, y), every texel holds that function at its
    own point. A scan beyond eye_chart_reach_mm gives no eye textures (the cylinder keeps them)."""
    from facefit.texture.eyes import eye_charts, eye_textures
    from facefit.texture.fill import ScanLookup

    T = head.head_frame()
    P = head.vertices @ T[:3, :3].T + T[:3, 3]  # the generic head in its own frame: forward is +z
    lm = head.points("landmarks")
    z_eyes = max(P[lm[n], 2] for n in ("en_l", "ex_l", "en_r", "ex_r"))
    img = _gradient_image(200, 240)
    for gap, want in ((5.0, 2), (200.0, 0)):
        plane = _plane_scan(61)
        V = np.column_stack([plane.vertices[:, 0] * 1.2 - 60.0, plane.vertices[:, 1] - 40.0,
                             np.full(plane.n_vertices, z_eyes + gap)])
        lookup = ScanLookup.build(Mesh(V, plane.faces, uv=plane.uv), img)
        eyes = eye_textures(P, head.faces, lookup, cfg, np.array([0.0, 0.0, 1.0]))
        assert len(eyes) == want
    charts = {c.side: c for c in eye_charts(float(cfg.eye_chart_px_per_mm))}
    for e in eyes:
        chart = charts[e.side]
        w, h = chart.size
        assert e.material == f"eye_{e.side}" and e.image.shape == (h, w, 3) and e.report["seen"] == 1.0
        assert np.array_equal(e.faces, chart.faces) and (e.face_uv >= 0).all() and (e.face_uv <= 1).all()
        assert np.sign(P[head.faces[e.faces]][..., 0].mean()) == (1 if e.side == "l" else -1)  # x: the subject's left
        on = np.flatnonzero(chart.texel_face >= 0)
        b, f = chart.texel_bary[on], head.faces[chart.texel_face[on]]
        xy = np.einsum("kc,kcj->kj", b, P[f][..., :2])
        want_rg = np.column_stack([(xy[:, 0] + 60.0) / 120.0, (xy[:, 1] + 40.0) / 100.0])
        got = e.image.reshape(-1, 3)[on, :2] / 255.0
        assert np.abs(got - want_rg).max() < 3.0 / 255


def test_psnr_over_a_mask():
    """texture.figures.psnr_over (the eye figures' measure): only the masked pixels count."""
    from facefit.texture.figures import psnr_over

    ref = np.full((4, 5, 3), 100, np.uint8)
    img = ref.copy()
    img[:2] += 10  # the masked rows differ by 10 levels in each channel
    img[2:] = 0  # the rest is far off, but outside the mask
    mask = np.zeros((4, 5), bool)
    mask[:2] = True
    psnr, dist = psnr_over(img, ref, mask)
    assert psnr == pytest.approx(-20.0 * np.log10(10 / 255)) and dist == pytest.approx(10 * np.sqrt(3))
