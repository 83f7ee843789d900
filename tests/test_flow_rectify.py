"""Distorted lines of sight: the per-view cubic warp of ``fit_geometry`` (``flow/_rectify.py``)
against the exact ray model, the Keys-cubic view resampling against an analytic image, and
MART on rectified views against MART on the unrectified ones."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lffsi_jax.flow import RayProjector, fit_geometry, flow_settings, mart, particle_views
from lffsi_jax.flow._ideal import particle_volume
from lffsi_jax.flow._rectify import ViewWarp, rectify_views
from lffsi_jax.optics import crop, imperx_b6620

BASE = crop(imperx_b6620(), 40, 40)
CAM = BASE.replace(distortion=(1e-2, 0.0))  # k1 = 1e-2 mm⁻²: 0.23 px off affine in this volume
SET = flow_settings(BASE, raw=False)
GRID = SET.grid()


@pytest.fixture(scope="module")
def geometry():
    return fit_geometry(RayProjector(CAM), GRID, SET.uv, (40, 40))


def test_distorted_lines_of_sight_factor_after_a_cubic_warp(geometry):
    with pytest.raises(ValueError, match=r"not affine per depth slice.*0\.2\d\d px"):
        fit_geometry(RayProjector(CAM), GRID, SET.uv, (40, 40), rectify=False)
    assert geometry.warp is not None and float(geometry.residual) < 1e-3
    # rectified position p (the affine geometry) + the view's warp = the exact projection
    rng = np.random.default_rng(0)
    nz, ny, nx = GRID.shape
    ijz = np.stack([rng.uniform(0, nx - 1, 200), rng.uniform(0, ny - 1, 200)], 1)
    zs = rng.integers(0, nz, 200)
    xyz = GRID.index_to_world(jnp.asarray(np.column_stack([ijz, zs]), jnp.float32))
    worst = naive = 0.0
    for k in (0, 24, 48):
        exact = np.asarray(RayProjector(CAM)(xyz, SET.uv[k]))
        lin, q0 = np.asarray(geometry.linear)[zs], np.asarray(geometry.q_offset)[zs]
        p = np.einsum("ncd,nd->nc", lin, ijz) + q0 + np.asarray(geometry.disparity)[k, zs]
        warped = p + np.asarray(geometry.warp.offset(jnp.asarray(p, jnp.float32), k))
        worst = max(worst, np.abs(warped - exact).max())
        naive = max(naive, np.abs(p - exact).max())
    assert worst < 2e-3 < 0.05 < naive  # the warp is what closes the gap


def test_undistorted_geometry_has_no_warp():
    geo = fit_geometry(RayProjector(BASE), GRID, SET.uv, (40, 40))
    assert geo.warp is None and float(geo.residual) < 1e-3


def _blobs(p, centres, sigma=1.5):
    d = p[..., None, :] - centres
    return np.exp(-0.5 * (d**2).sum(-1) / sigma**2).sum(-1)


def test_rectify_samples_each_view_through_its_warp():
    rng = np.random.default_rng(1)
    n_t, n_s, k = 30, 36, 3
    centres = rng.uniform([6, 6], [n_s - 6, n_t - 6], (k, 12, 2))
    t, s = np.meshgrid(np.arange(n_t), np.arange(n_s), indexing="ij")
    p = np.stack([s, t], -1).astype(np.float64)
    views = np.stack([_blobs(p, c) for c in centres]).astype(np.float32)
    coef = rng.normal(0, 0.15, (k, 10, 2)).astype(np.float32)  # offsets up to 2–3 px
    warp = ViewWarp(jnp.asarray(coef), jnp.array([n_s / 2, n_t / 2]), jnp.array([10.0, 10.0]))
    out = np.asarray(rectify_views(views, warp))
    inner = (slice(3, -3), slice(3, -3))
    for i in range(k):
        q = p + np.asarray(warp.offset(jnp.asarray(p, jnp.float32), i))
        truth = _blobs(q, centres[i])
        err = np.abs(out[i] - truth)[inner].max()
        moved = np.abs(views[i] - truth)[inner].max()
        assert err < 0.03 < 0.1 < moved  # measured: 0.012–0.023 against 0.19–0.46


@given(st.integers(0, 2), st.integers(-2, 2), st.integers(-2, 2))
def test_rectify_is_exact_at_whole_pixel_warps(seed, ds, dt):
    views = np.random.default_rng(seed).random((2, 12, 14)).astype(np.float32)
    coef = np.zeros((2, 10, 2), np.float32)
    coef[:, 0] = (ds, dt)  # the constant term: a whole-pixel shift
    warp = ViewWarp(jnp.asarray(coef), jnp.zeros(2), jnp.ones(2))
    out = np.asarray(rectify_views(views, warp))
    t0, t1, s0, s1 = 2 + max(0, -dt), 10 - max(0, dt), 2 + max(0, -ds), 12 - max(0, ds)
    ref = views[:, t0 + dt : t1 + dt, s0 + ds : s1 + ds]
    np.testing.assert_allclose(out[:, t0:t1, s0:s1], ref, atol=1e-6)


def test_mart_on_rectified_views_recovers_the_undistorted_quality(geometry):
    b = np.asarray(SET.volume_mm, float).reshape(3, 2)
    u = np.asarray(jax.random.uniform(jax.random.key(1), (300, 3)))
    pos = jnp.asarray(b[:, 0] + u * (b[:, 1] - b[:, 0]), jnp.float32)
    ref = np.asarray(particle_volume(GRID, pos))

    def quality(geo, views):
        v = np.asarray(mart(geo, views, settings=SET.mart_settings()).volume)
        return float((v * ref).sum() / np.sqrt((v * v).sum() * (ref * ref).sum()))

    views = particle_views(RayProjector(CAM), SET.uv, (40, 40), pos)
    rectified = quality(geometry, views)  # mart rectifies through geometry.warp
    affine = fit_geometry(RayProjector(CAM), GRID, SET.uv, (40, 40), rectify=False, tol=0.5)
    unrectified = quality(affine, views)
    clean = quality(
        fit_geometry(RayProjector(BASE), GRID, SET.uv, (40, 40)),
        particle_views(RayProjector(BASE), SET.uv, (40, 40), pos),
    )
    # measured: clean 0.333, rectified 0.343, unrectified 0.317
    assert rectified > clean - 0.01 and rectified > unrectified + 0.015
