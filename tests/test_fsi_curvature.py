"""The recomposed surface curvatures (``fsi.curvature_maps``) come from
``structure.height_curvature`` (one implementation): mean, Gaussian and maximum principal
curvature against analytic surfaces."""

from __future__ import annotations

import numpy as np

from lffsi_jax.fsi import curvature_maps


def _grid(h=0.25, half=5.0):
    x = np.arange(-half, half + 1e-9, h)
    return x, *np.meshgrid(x, x)


def test_sphere_cap_mean_gauss_and_max_principal():
    r = 20.0
    _x, gx, gy = _grid()
    z = -np.sqrt(
        r**2 - gx**2 - gy**2
    )  # bulges towards +z: κ₁ = κ₂ = 1/r (structure's sign convention)
    c = curvature_maps(np.stack([z, z + 3.0]), 0.25, 0.25)  # two frames, batched
    inner = (slice(None), slice(2, -2), slice(2, -2))
    # float32 heights ≈ 20 mm: second differences carry ≈ 1e-7·20/h² = 3e-5 /mm of round-off,
    # truncation O(h² f'''') ≈ 1e-6; 2e-4 /mm (0.4 % of 1/r) covers both
    np.testing.assert_allclose(c["mean"][inner], 1 / r, atol=2e-4)
    np.testing.assert_allclose(c["k_max"][inner], 1 / r, atol=2e-4)
    np.testing.assert_allclose(c["gauss"][inner], 1 / r**2, atol=2e-5)
    assert all(v.dtype == np.float32 and v.shape == (2, *z.shape) for v in c.values())


def test_saddle_against_monge_patch_formulas():
    a, b = 0.05, -0.03
    _x, gx, gy = _grid()
    z = a * gx**2 + b * gy**2
    p, q = 2 * a * gx, 2 * b * gy
    w2 = 1 + p**2 + q**2
    hh = (2 * a * (1 + q**2) + 2 * b * (1 + p**2)) / (2 * w2**1.5)  # classical Monge-patch H and K
    kk = 4 * a * b / w2**2
    k1, k2 = hh + np.sqrt(hh**2 - kk), hh - np.sqrt(hh**2 - kk)
    c = curvature_maps(z, 0.25, 0.25)
    inner = (slice(2, -2), slice(2, -2))  # the outer two rings use one-sided differences
    # central differences of a quadratic are exact (first and second derivatives); float32
    # round-off of heights ≤ 2 mm over h² = 0.0625 mm²: ≈ 1e-5 /mm
    np.testing.assert_allclose(c["mean"][inner], hh[inner], atol=3e-5)
    np.testing.assert_allclose(c["gauss"][inner], kk[inner], atol=1e-5)
    np.testing.assert_allclose(
        c["k_max"][inner], np.where(np.abs(k1) >= np.abs(k2), k1, k2)[inner], atol=3e-5
    )
    assert np.all(c["gauss"][inner] < 0)  # a saddle


def test_nan_holes_stay_local_and_tiny_grids_are_nan():
    _x, gx, _gy = _grid(0.5)
    z = 0.02 * gx**2
    z[10, 10] = np.nan  # one missing height-map node
    c = curvature_maps(z, 0.5, 0.5)
    bad = ~np.isfinite(c["mean"])
    # second derivatives reach two nodes (gradient of gradient): the hole spoils a 5×5 block at most
    assert bad[10, 10] and not bad[:8].any() and not bad[13:].any() and bad.sum() <= 25
    np.testing.assert_allclose(c["mean"][2:6, 2:-2], np.nan_to_num(c["mean"][2:6, 2:-2]), atol=0)
    small = curvature_maps(np.ones((2, 5), np.float32), 0.5, 0.5)
    assert all(np.isnan(v).all() and v.shape == (2, 5) for v in small.values())
