"""Inverse-DLFC triangulation: recovery of forward-mapped points, flags, uncertainty."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lffsi_jax.calib import dlfc_map, fit_dlfc, triangulate, view_grid
from lffsi_jax.optics import crop, imperx_b6620, project

UV = view_grid(5)


@pytest.fixture(scope="module")
def model():
    cam = crop(imperx_b6620(), 96, 64)
    g = np.arange(-7.0, 8.0)
    pts = np.array([(x, y, z) for z in np.linspace(-20, 20, 9) for x in g for y in g[2:-2]])
    xyz, uv = np.repeat(pts, len(UV), 0), np.tile(UV, (len(pts), 1))
    st_ = np.asarray(
        jax.vmap(project, (None, 0, 0))(
            cam, jnp.asarray(xyz, jnp.float32), jnp.asarray(uv, jnp.float32)
        )
    )
    return fit_dlfc(xyz, uv, st_, order=4)[0]


def _points(rng, n, zlo=3.0):
    z = rng.uniform(zlo, 18, n) * rng.choice([-1, 1], n)
    return np.stack([rng.uniform(-6, 6, n), rng.uniform(-4, 4, n), z], 1)


def test_forward_mapped_points_recovered(model, rng):
    xyz = _points(rng, 256)
    st_ = np.asarray(dlfc_map(model, xyz[:, None, :], UV[None]))
    res = triangulate(model, st_, UV)
    assert bool(jnp.all(res.converged))
    err = np.abs(np.asarray(res.xyz) - xyz)
    # exact data, float32: x, y to 1e-4 mm; z is ~10× less sensitive (baseline/distance) → 2e-3 mm
    assert err[:, :2].max() < 1e-4 and err[:, 2].max() < 2e-3
    assert float(jnp.max(res.rms)) < 1e-3  # lenslets: float32 round-off only
    # the optimistix Levenberg–Marquardt path reaches the same minimiser
    ref = triangulate(model, st_[:32], UV, method="optimistix", rtol=1e-5, atol=1e-5)
    assert bool(jnp.all(ref.converged))
    np.testing.assert_allclose(np.asarray(ref.xyz), np.asarray(res.xyz)[:32], atol=2e-3)


def test_noise_and_mask(model, rng):
    xyz = _points(rng, 128)
    st_ = np.asarray(dlfc_map(model, xyz[:, None, :], UV[None]))
    sigma = 0.05  # lenslets
    noisy = np.array(st_ + rng.normal(0, sigma, st_.shape))
    valid = rng.random(st_.shape[:2]) > 0.3
    noisy[~valid] = 1e6  # garbage where masked: must be ignored
    res = triangulate(model, noisy, UV, valid)
    assert bool(jnp.all(res.converged))
    err = np.asarray(res.xyz) - xyz
    sig = np.asarray(res.sigma)
    # the Gauss–Newton σ must describe the scatter:
    # normalised errors have unit RMS (±25 % for 128 pts)
    ratio = np.sqrt(np.mean((err / sig) ** 2, axis=0))
    assert np.all((ratio > 0.75) & (ratio < 1.25)), ratio
    np.testing.assert_allclose(
        np.asarray(res.rms), sigma * np.sqrt(2), rtol=0.3
    )  # 2D RMS of N(0, σ²) pairs


def test_unconvergeable_points_are_flagged(model, rng):
    xyz = _points(rng, 4)
    st_ = np.array(dlfc_map(model, xyz[:, None, :], UV[None]))
    valid = np.ones(st_.shape[:2], bool)
    valid[0] = False
    valid[1, 1:] = False  # a single view cannot give depth
    st_[2] = np.nan  # all NaN = no valid view
    res = triangulate(model, st_, UV, valid)
    assert np.asarray(res.converged).tolist() == [False, False, False, True]
    assert np.asarray(res.n_valid).tolist() == [0, 1, 0, len(UV)]


def test_focal_plane_has_large_z_uncertainty(model):
    xyz = np.array([[1.0, 1.0, 0.05], [1.0, 1.0, 12.0]])
    st_ = np.asarray(dlfc_map(model, xyz[:, None, :], UV[None]))
    res = triangulate(model, st_, UV, sigma_floor=0.02)
    sz = np.asarray(res.sigma)[:, 2]
    # at z ≈ 0 the views spread < 0.5 lenslet: σ_z ≥ z_band/√3·(1 − spread/0.5) ≫ the GN σ at 12 mm
    assert sz[0] > 0.3 and sz[0] > 10 * sz[1]


def test_shape_errors(model):
    with pytest.raises(ValueError, match="must be"):
        triangulate(model, np.zeros((3, len(UV), 2)), UV[:5])
