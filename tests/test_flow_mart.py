"""MLOS / MART: non-negativity, monotone projection error on consistent data, reconstruction
quality Q under model mismatch, and the ideal-solution particle volume."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from lffsi_jax.flow import (
    RayProjector,
    VolumeGrid,
    blur_views,
    fit_geometry,
    forward_project,
    mart,
    mlos,
    particle_views,
    particle_volume,
    quality,
)
from lffsi_jax.optics import crop, imperx_b6620

CAM = crop(imperx_b6620(), 64, 64)
PROJ = RayProjector(CAM)
U = np.arange(-4.0, 5.0, 2.0, dtype=np.float32)
UV = np.stack(np.meshgrid(U, U, indexing="xy"), -1).reshape(-1, 2)  # 25 views over the aperture
GRID = VolumeGrid.from_bounds((-4.0, 4.0, -4.0, 4.0, -2.0, 2.0), 0.125)  # 64 × 64 × 32 voxels
GEOM = fit_geometry(PROJ, GRID, UV, (64, 64))
BOX = jnp.array([[-3.8, 3.8], [-3.8, 3.8], [-1.8, 1.8]])


def random_particles(key, n, box):
    return box[None, :, 0] + jax.random.uniform(key, (n, 3)) * (box[:, 1] - box[:, 0])[None, :]


@pytest.fixture(scope="module")
def particles():
    pos = random_particles(jax.random.key(11), 300, BOX)
    return pos, particle_volume(GRID, pos)


def test_mart_consistent_data_monotone_and_nonnegative(particles):
    _, truth = particles
    views = forward_project(GEOM, truth)  # exactly consistent data: I = A E_true
    res = mart(GEOM, views, iterations=6, relaxation=0.8, views_per_block=5, exact_error=True)
    err = np.asarray(res.error)
    assert float(jnp.min(res.volume)) >= 0.0
    # MART on consistent data: each sweep lowers ‖AE − I‖ (allow float32 noise of 1e-6 relative)
    assert np.all(np.diff(err) <= 1e-6), err
    assert err[-1] < 0.5 * err[0]
    # on consistent data MART must beat its MLOS start clearly
    assert float(quality(res.volume, truth)) > float(quality(mlos(GEOM, views), truth)) + 0.1


def test_mart_with_model_mismatch_reaches_quality(particles):
    pos, truth = particles
    # views rendered by a different route: Gaussian blobs (σ = 0.7 lenslets) at the exact ray-model
    # projections (MART's operator is a two-stage bilinear footprint), plus 1 % uniform noise
    views = particle_views(PROJ, UV, (64, 64), pos, sigma_px=0.7)
    views = views + 0.01 * jnp.max(views) * jax.random.uniform(jax.random.key(5), views.shape)
    res = mart(GEOM, views, iterations=8, relaxation=0.8, views_per_block=5)
    q, q0 = float(quality(res.volume, truth)), float(quality(mlos(GEOM, views), truth))
    assert float(jnp.min(res.volume)) >= 0.0
    # A plenoptic camera's angular baseline is small: disparity 0.23 lenslets/mm for the outer
    # views, so a particle image of σ = 0.7 lenslets spreads over ~±3 mm (±24 voxels) in depth
    # along its lines of sight; Q against compact 3×3×3-voxel truth is therefore far below the
    # ≈0.75 of tomographic PIV. Measured: Q ≈ 0.38 (MLOS 0.25) for 100–400 particles; thresholds
    # leave ~20 % margin and require a clear gain over MLOS.
    assert q > 0.3, q
    assert q > 1.25 * q0, (q, q0)


def test_mart_bad_inputs():
    views = jnp.ones((25, 64, 64))
    with pytest.raises(ValueError, match="must divide"):
        mart(GEOM, views, views_per_block=4)
    with pytest.raises(ValueError, match=r"\(K, n_t, n_s\)"):
        mart(GEOM, views[:, :32])
    with pytest.raises(ValueError, match="init"):
        mart(GEOM, views, init="zeros")


def test_quality_definition(rng):
    a = rng.uniform(size=(4, 5, 6))
    np.testing.assert_allclose(quality(a, 3 * a), 1.0, rtol=1e-6)
    b = rng.uniform(size=(4, 5, 6))
    want = np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b))
    np.testing.assert_allclose(quality(a, b), want, rtol=1e-5)


def test_ideal_particle_volume_vs_numpy(rng):
    grid = VolumeGrid.from_bounds((0.0, 2.0, 0.0, 2.0, 0.0, 1.0), 0.1)
    pos = rng.uniform([0.3, 0.3, 0.3], [1.7, 1.7, 0.7], (20, 3)).astype(np.float32)
    val = rng.uniform(1, 2, 20).astype(np.float32)
    got = np.asarray(
        particle_volume(grid, jnp.asarray(pos), jnp.asarray(val), sigma_vox=0.6, chunk=8)
    )
    ref = np.zeros(grid.shape)
    origin = np.asarray(grid.origin, float)
    for p, v in zip(pos, val, strict=True):
        f = (p - origin) / 0.1  # (i, j, l)
        c = np.round(f).astype(int)
        blob = {}
        for dl in (-1, 0, 1):
            for dj in (-1, 0, 1):
                for di in (-1, 0, 1):
                    q = c + np.array([di, dj, dl])
                    blob[tuple(q)] = np.exp(-0.5 * np.sum((q - f) ** 2) / 0.36)
        tot = sum(blob.values())
        for (i, j, l_), w in blob.items():
            ref[l_, j, i] += v * w / tot
    # float32 vs float64: ~1e-6 relative to blob weights ≤ 2
    np.testing.assert_allclose(got, ref, atol=1e-5)
    np.testing.assert_allclose(got.sum(), val.sum(), rtol=1e-5)  # all particles inside: mass kept


@pytest.mark.parametrize("sigma", [0.5, 0.8, 1.6])
def test_view_blur_matches_scipy_and_feeds_mart(particles, sigma, rng):
    """``blur_views`` is SciPy's ``gaussian_filter(mode="nearest")`` over (t, s) of every view
    (float32 sums: 1e-5 relative), and ``mart(view_blur=σ)`` reconstructs the blurred views."""
    v = rng.random((3, 20, 17)).astype(np.float32)
    ref = gaussian_filter(v.astype(np.float64), (0, sigma, sigma), mode="nearest")
    np.testing.assert_allclose(
        np.asarray(blur_views(jnp.asarray(v), sigma)), ref, rtol=1e-5, atol=1e-6
    )
    views = forward_project(GEOM, particles[1])
    a = mart(GEOM, views, iterations=2, views_per_block=5, view_blur=sigma).volume
    b = mart(GEOM, blur_views(views, sigma), iterations=2, views_per_block=5).volume
    np.testing.assert_allclose(
        np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6 * float(jnp.max(b))
    )
    with pytest.raises(ValueError, match="blur"):
        blur_views(jnp.asarray(v), 0.0)
