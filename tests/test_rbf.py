"""The RBF interpolator (Eq. 1-4, Eq. 8-12): exactness, affine reproduction, kernels, errors, save/load."""
import numpy as np
import pytest

from facefit.errors import FacefitError
from facefit.rbf import KERNELS, RBFInterpolator


def _cloud(n=40, d=3, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, d)) * 50.0 + 100.0


@pytest.mark.parametrize("kernel", KERNELS)
def test_exact_at_centres(kernel):
    x = _cloud()
    f = np.sin(x / 30.0)
    rbf = RBFInterpolator(kernel).fit(x, f)
    np.testing.assert_allclose(rbf(x), f, atol=1e-6)


@pytest.mark.parametrize("kernel", KERNELS)
def test_affine_field_reproduced(kernel):
    x = _cloud()
    M = np.array([[1.1, 0.2, 0.0], [-0.1, 0.9, 0.3], [0.05, 0.0, 1.2]])
    t = np.array([3.0, -2.0, 7.0])
    rbf = RBFInterpolator(kernel, affine=True).fit(x, x @ M.T + t)
    q = _cloud(200, seed=1) * 1.5
    np.testing.assert_allclose(rbf(q), q @ M.T + t, atol=1e-5)
    assert np.abs(rbf.coef).max() < 1e-6  # Eq. 4: the radial part vanishes for an affine field


def test_no_affine_part_differs_off_centres():
    x = _cloud()
    f = x @ np.array([1.0, 2.0, 3.0])
    rbf = RBFInterpolator("multiquadric", affine=False).fit(x, f)
    np.testing.assert_allclose(rbf(x), f, atol=1e-6)
    q = x.mean(0) + 500.0
    assert abs(rbf(q[None])[0] - q @ [1.0, 2.0, 3.0]) > 1.0


def test_smoothing_approximates():
    x = _cloud(100)
    rng = np.random.default_rng(3)
    clean = np.cos(x[:, :1] / 40.0)
    noisy = clean + rng.normal(scale=0.2, size=clean.shape)
    exact = RBFInterpolator("multiquadric", smoothing=0.0).fit(x, noisy)
    smooth = RBFInterpolator("multiquadric", smoothing=0.1).fit(x, noisy)
    np.testing.assert_allclose(exact(x), noisy, atol=1e-6)
    assert np.abs(smooth(x) - noisy).mean() > 0.01  # no longer interpolates the noise
    assert np.abs(smooth(x) - clean).mean() < np.abs(noisy - clean).mean()


def test_per_centre_rho_is_nearest_distance():
    x = np.array([[0, 0, 0], [1, 0, 0], [0, 3, 0], [0, 0, 5], [4, 4, 4.0]])
    rbf = RBFInterpolator().fit(x, np.arange(5.0))
    np.testing.assert_allclose(rbf.rho[:2], [1.0, 1.0])
    np.testing.assert_allclose(rbf.rho[2], 3.0)


def test_errors():
    x = _cloud(20)
    with pytest.raises(FacefitError, match="same spot"):
        RBFInterpolator().fit(np.vstack([x, x[3:4]]), np.zeros(21))
    flat = x.copy()
    flat[:, 2] = 1.0
    with pytest.raises(FacefitError, match="degenerate"):
        RBFInterpolator(affine=True).fit(flat, np.zeros(20))
    RBFInterpolator(affine=False).fit(flat, np.zeros(20))  # fine without the affine part
    bad = x.copy()
    bad[4, 1] = np.nan
    with pytest.raises(FacefitError, match="NaN"):
        RBFInterpolator().fit(bad, np.zeros(20))
    with pytest.raises(FacefitError, match="kernel"):
        RBFInterpolator("cubic")
    with pytest.raises(FacefitError, match="values"):
        RBFInterpolator().fit(x, np.zeros(19))
    with pytest.raises(FacefitError, match="not fitted"):
        RBFInterpolator()(x)
    with pytest.raises(FacefitError, match="singular"):
        # gaussian kernel with a huge locality: all columns identical to machine precision
        RBFInterpolator("gaussian", affine=False, rho=1e9).fit(x, np.arange(20.0))


def test_save_load(tmp_path):
    x = _cloud()
    f = np.stack([np.sin(x[:, 0] / 20), np.cos(x[:, 1] / 25)], 1)
    rbf = RBFInterpolator("thin_plate", smoothing=0.01).fit(x, f)
    path = rbf.save(tmp_path / "warp.npz")
    back = RBFInterpolator.load(path)
    q = _cloud(50, seed=5)
    np.testing.assert_allclose(back(q), rbf(q), atol=1e-12)
    assert back.kernel == "thin_plate" and not list(tmp_path.glob("*.tmp*"))


def test_chunked_evaluation_matches():
    x = _cloud()
    rbf = RBFInterpolator().fit(x, np.sin(x))
    q = _cloud(1000, seed=9)
    np.testing.assert_allclose(rbf(q, chunk=7), rbf(q), atol=1e-10)
