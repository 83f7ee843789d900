"""The matrix-product Gaussian view sampler (``lightfield._tapered``) against the per-tap
gather kernel it replaces (``_sample.gaussian`` with the taper), on small frames: the same
numbers up to float32 summation order, on rectangular, rotated and hexagonal grids, with and
without the flat-field/fill path, with centres near and past the image edge."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax import lightfield as lf
from lffsi_jax.lightfield import _decode
from lffsi_jax.lightfield._tapered import patch_reach

# float32: the gather kernel and the products sum the same ≤ 49 weighted taps in another
# order; each sum is off by a few ulp of its largest term, so 4e-6 of the frame's maximum
TOL = 4e-6


def _both(raw, grid, uv, dark=None, white=None):
    """(gather kernel, matrix products) views of one frame through ``_views_kernel``."""
    raw, d, w = _decode._prepare(jnp.asarray(raw, jnp.float32), grid, dark, white)
    kw = dict(kind=grid.kind, resample=1, chunk=3, kernel="gaussian", status=grid.status)
    uv = jnp.asarray(uv, jnp.float32)
    old = _decode._views_kernel(raw, d, w, grid.centers, uv, **kw)[0]
    new = _decode._views_kernel(
        raw, d, w, grid.centers, uv, reach=_decode._reach(grid, "gaussian"), **kw
    )[0]
    return np.asarray(old), np.asarray(new)


def _check(old, new, grid=None, uv=None):
    """Equal within ``TOL``; with ``grid`` and ``uv``, where the sample position lies within 1
    px of the image (the gather kernel clips one beyond that to the border and taps around
    there, the products tap around the position itself: a lenslet centred off the image)."""
    scale = np.max(np.abs(old))
    assert scale > 0 and np.std(old) > 0.05 * scale  # a textured frame, not a flat one
    if grid is not None:
        pos = np.asarray(grid.centers)[None] + np.asarray(uv, np.float32)[:, None, None]
        h, w = grid.image_shape
        ok = (pos[..., 0] >= -1) & (pos[..., 0] <= w) & (pos[..., 1] >= -1) & (pos[..., 1] <= h)
        assert ok.mean() > 0.8
        old, new = old[ok], new[ok]
    np.testing.assert_allclose(new, old, rtol=0, atol=TOL * scale)


@settings(deadline=None, max_examples=8)
@given(
    ox=st.floats(-3.0, 9.0),
    oy=st.floats(-3.0, 9.0),
    pitch=st.sampled_from([9.3, 10.0, 14.03]),
    rot=st.floats(-0.05, 0.05),
    seed=st.integers(0, 2**16),
)
def test_tapered_views_equal_gather_kernel(ox, oy, pitch, rot, seed):
    """Random origins (some lenslets' centres off the image), pitches (integer included) and
    small rotations; views at sub-pixel (u, v) out to the microimage edge."""
    rng = np.random.default_rng(seed)
    raw = rng.uniform(0, 4000, (100, 120)).astype(np.float32)
    basis = pitch * np.array([[np.cos(rot), np.sin(rot)], [-np.sin(rot), np.cos(rot)]])
    grid = lf.LensletGrid("rectangular", raw.shape, (ox, oy), basis, n_s=9, n_t=7)
    uv = np.concatenate([[[0.0, 0.0], [5.0, -4.0], [-6.4, 0.3]], rng.uniform(-5, 5, (4, 2))])
    _check(*_both(raw, grid, uv), grid, uv)


@pytest.mark.parametrize("kind", ["hexagonal"])  # the rectangular grids: above
def test_tapered_views_equal_gather_kernel_flat_field(kind, rng):
    """Dark subtraction, per-pixel flat-fielding, devignetting and the fill of unlit lenslets
    (``_decode_kernel``'s white path samples two images by the kernel)."""
    raw = rng.uniform(100, 4000, (96, 128)).astype(np.float32)
    dark = rng.uniform(0, 50, raw.shape).astype(np.float32)
    white = rng.uniform(2000, 3000, raw.shape).astype(np.float32)
    white[40:52, 60:75] = 0.0  # an unlit lenslet, filled from its neighbours
    basis = [[11.5, 0.0], [0.0, 11.5 * np.sqrt(3) / 2]] if kind == "hexagonal" else np.eye(2) * 11.5
    grid = lf.LensletGrid(kind, raw.shape, (7.2, 6.6), basis, n_s=10, n_t=9)
    uv = np.array([[0.0, 0.0], [2.5, -1.5], [-4.0, 3.0]], np.float32)
    old, new = _both(raw, grid, uv, dark, white)
    _check(old, new)
    bilinear = np.asarray(
        lf.perspective_views(raw, grid, uv, resample=1, dark=dark, white=white)[0]
    )
    assert np.max(np.abs(new - bilinear)) > 100 * TOL * np.max(np.abs(old))  # another kernel


def test_patch_reach_covers_the_taper():
    """The patch holds every pixel within radius + ½ px of a centre (where the taper can be >
    0): reach > radius, and one pixel fewer would not."""
    for pitch in (9.3, 10.0, 11.5, 14.03, 15.0):
        c = np.array([[[5.0, 5.0], [5.0 + pitch, 5.0]]], np.float32)
        radius = 0.5 * pitch - 0.5
        reach = patch_reach(c)
        assert radius < reach <= radius + 1
