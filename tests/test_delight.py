"""Shading removal (facefit.texture.delight): a known albedo under a known lighting comes back; an
unshaded scan is left as it is."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from facefit.mesh import Mesh


@pytest.fixture(scope="module")
def cfg(texture_cfg):
    return texture_cfg


def lambert(normals: np.ndarray, light: np.ndarray, ambient: float) -> np.ndarray:
    """(k,) ambient + (1 - ambient) max(0, n.l): a point light's clamped cosine (not a spherical
    harmonic expansion: the fit must approximate it, as it must a real light)."""
    return ambient + (1.0 - ambient) * np.clip(normals @ light, 0.0, None)


def test_fit_shading_recovers_albedo_with_outliers():
    from facefit.texture.delight import fit_shading

    rng = np.random.default_rng(1)
    n = rng.standard_normal((20000, 3))
    n[:, 2] = np.abs(n[:, 2])  # a face: the front hemisphere only
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    albedo = np.array([0.75, 0.55, 0.45]) * (1.0 + 0.03 * rng.standard_normal((len(n), 1)))
    dark = rng.random(len(n)) < 0.08  # brows, stubble: a tenth of the texels, far darker
    albedo[dark] *= 0.3
    light = np.array([-0.5, 0.6, 0.62]) / np.linalg.norm([-0.5, 0.6, 0.62])
    s = lambert(n, light, 0.3)
    colours = albedo * s[:, None]
    shade = fit_shading(colours, n, order=2)
    back = shade.remove(colours, n)
    ratio = (back / albedo).mean(1)[~dark]
    before = (colours / albedo).mean(1)[~dark]
    # the shading's pattern (log sd 0.45: a factor of 3) is gone but for what order 2 cannot hold of
    # a clamped cosine (0.055)
    assert np.log(before).std() > 0.4
    assert np.log(ratio).std() < 0.07
    # the skin's mean tone is kept (the mean shading over the skin is 1), not darkened or greyed
    assert abs(back[~dark].mean() / colours[~dark].mean() - 1.0) < 0.1
    # the dark outliers were left out of the fit
    assert shade.report["inlier_share"] < 0.97
    # the light's direction is found (its first-order part)
    assert np.dot(shade.report["light_direction"], light) > 0.9


def shaded_head_scan(head, cfg, shading):
    """The generic head as a scan with the cylinder's uv and an image (H, W, 3) uint8 of a skin
    albedo with fine detail times shading(normals (k, 3)) -> (k,) at each texel's point. Returns
    (scan, image, albedo image (H, W, 3) float, the configuration)."""
    from facefit.mesh import vertex_normals
    from facefit.texture.cylinder import cylinder_axes, cylindrical_coordinates, height_range
    from facefit.texture.fill import interpolate, texture_layout

    W, H = 400, 250
    tc = replace(cfg, width=W, height=H, sigma_floor=1.0, seen_erosion_texels=0)
    axes = cylinder_axes(head.vertices)
    u, h, _ = cylindrical_coordinates(head.vertices, axes)
    lo, hi = height_range(head.vertices, axes)
    v = cfg.v_margin + (1 - 2 * cfg.v_margin) * (h - lo) / (hi - lo)
    layout = texture_layout(tc)
    N = interpolate(layout.tbary, vertex_normals(head.vertices, head.faces), head.faces[layout.tface])
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    rng = np.random.default_rng(3)
    albedo = np.array([0.72, 0.56, 0.46]) * (1.0 + 0.02 * rng.standard_normal((H * W, 1)))
    shade = np.ones(H * W)
    shade[layout.cov_idx] = shading(N)
    img = (albedo * shade[:, None])[layout.nearest]  # no black beside the covered texels
    image = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(H, W, 3)
    scan = Mesh(head.vertices, head.faces, uv=np.column_stack([u, v]))
    return scan, image, albedo.reshape(H, W, 3), tc


def texture_of(head, scan, image, tc):
    from facefit.texture.binding import bind_to_image
    from facefit.texture.fill import ScanLookup, fill_texture

    b = bind_to_image(head.vertices, head.faces, scan.uv, np.ones(head.n_vertices, bool), image, tc, head=head)
    return fill_texture(head.vertices, head.faces, b, ScanLookup.build(scan, image), tc, head=head)


def test_texture_of_a_lit_head_is_its_albedo(head, cfg):
    """A known albedo under a light from above, the subject's right and the front: the seen texels of
    the delit texture are the albedo (times one gain), where the scanned ones carry the light."""
    R = head.head_frame()[:3, :3]
    light = R.T @ (np.array([-0.5, 0.55, 0.67]) / np.linalg.norm([-0.5, 0.55, 0.67]))  # head frame -> MakeHuman's
    scan, image, albedo, tc = shaded_head_scan(head, cfg, lambda n: lambert(n, light, 0.35))
    on = texture_of(head, scan, image, tc)
    off = texture_of(head, scan, image, replace(tc, delight=False))
    s = on.seen & off.seen & ~_socket(tc)
    assert s.sum() > 0.8 * on.covered.sum()
    r_on = (on.image[s].astype(float) / 255 / albedo[s]).mean(1)
    r_off = (off.image[s].astype(float) / 255 / albedo[s]).mean(1)
    # inside 2-98 %: the cylinder's folds (under the chin and nose) show texels of other skin
    def spread(r):
        lo, hi = np.quantile(np.log(r), [0.02, 0.98])
        return hi - lo

    assert spread(r_off) > 1.0  # the light spans a factor of about 3 over the head
    assert spread(r_on) < 0.25
    assert np.log(r_on).std() < 0.3 * np.log(r_off).std()
    # the mean tone stays: the texture does not turn dark or grey
    assert abs(on.image[s].mean() / off.image[s].mean() - 1.0) < 0.1
    rep = on.report["lighting"]
    assert rep["done"] and rep["shading_p5_p95"][1] / rep["shading_p5_p95"][0] > 2.0
    assert rep["log_brightness_sd_after"] < 0.3 * rep["log_brightness_sd_before"]


def test_unshaded_head_is_left_as_it_is(head, cfg):
    """No shading (an albedo with fine detail, as scanned): the removal changes nothing to speak of."""
    scan, image, albedo, tc = shaded_head_scan(head, cfg, lambda n: np.ones(len(n)))
    on = texture_of(head, scan, image, tc)
    off = texture_of(head, scan, image, replace(tc, delight=False))
    s = on.seen
    d = np.abs(on.image[s].astype(int) - off.image[s].astype(int))
    assert on.report["lighting"]["done"]
    assert np.quantile(d, 0.99) <= 2 and d.mean() < 0.5
    lo, hi = on.report["lighting"]["shading_p5_p95"]
    assert 0.98 < lo <= hi < 1.02


def _socket(tc):
    from facefit.texture.fill import texture_layout

    layout = texture_layout(tc)
    return layout.socket.reshape(layout.height, layout.width)


def test_cylindrical_scanner_axis_from_a_range_image():
    """A cylindrical range image (one column per angle, one row per height about a tilted axis) gives
    its axis back; the same points with photograph-like uv give none."""
    from facefit.texture.delight import cylindrical_scanner_axis, radial_view_cos

    rows, cols = 60, 120
    a = np.array([0.2, 0.95, -0.1])
    a /= np.linalg.norm(a)
    e1 = np.cross(a, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    centre = np.array([30.0, -20.0, 5.0])
    j, i = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    theta = 2 * np.pi * (i + 0.5) / cols
    height = 200.0 * (1 - (j + 0.5) / rows) - 100.0
    radius = 90.0 + 10.0 * np.cos(3 * theta) + 0.1 * height  # a bumpy head, not a cylinder
    P = (centre + height[..., None] * a + radius[..., None] * (np.cos(theta)[..., None] * e1
                                                              + np.sin(theta)[..., None] * e2)).reshape(-1, 3)
    uv = np.stack([(i + 0.5) / cols, 1 - (j + 0.5) / rows], -1).reshape(-1, 2)
    axis = cylindrical_scanner_axis(P, uv)
    assert axis is not None
    c, d = axis
    assert abs(abs(d @ a) - 1.0) < 1e-3
    off = (c - centre) - ((c - centre) @ a) * a
    assert np.linalg.norm(off) < 1.0
    # the scanner's ray to a point on the surface's outward radial normal is square on
    radial = (P - centre) - ((P - centre) @ a)[:, None] * a
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    assert np.allclose(radial_view_cos(P, radial, axis), 1.0, atol=1e-3)
    # photographs' free uv (not a grid running once round the points): no axis
    rng = np.random.default_rng(0)
    assert cylindrical_scanner_axis(P, rng.random((len(P), 2))) is None
    assert cylindrical_scanner_axis(P, np.stack([0.5 * uv[:, 0], uv[:, 1]], 1)) is None
