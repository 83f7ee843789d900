"""3D PIV in cache-sized window chunks (the CPU default) against whole-grid window stacks."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from lffsi_jax.correlate import (
    correlate_windows,
    extract_windows,
    find_peaks,
    piv3d,
    window_grid,
)
from lffsi_jax.correlate._multipass import _peaks_on_grid, auto_window_batch
from lffsi_jax.correlate._testing import particle_pair


def test_chunk_sizes_follow_the_window_volume():
    # about half a million voxels per chunk on CPU: 32³ → 16 windows, 48³ → 4, 64³ → 2
    assert [auto_window_batch((w,) * 3) for w in (16, 32, 48, 64, 128)] == [128, 16, 4, 2, 1]


def test_chunked_3d_piv_equals_whole_grid(rng):
    shift = np.array([1.4, -0.8, 0.6])
    a, b = particle_pair((64, 48, 48), shift, rng, diameter=2.5, density=0.02)
    a, b = jnp.asarray(a), jnp.asarray(b)
    grid = window_grid(a.shape, 16, 8)
    # 7·5·5 = 175 windows of 16³: one chunk of 128 and a remainder of 47 in the default path
    assert grid.n_windows > auto_window_batch(grid.window) > grid.n_windows // 2
    chunked = piv3d(a, b, (16,), (8,))
    whole = piv3d(a, b, (16,), (8,), window_batch=grid.n_windows)
    # Same arithmetic per window: only float rounding may differ (none was measured).
    for f in ("displacement", "snr", "strength"):
        np.testing.assert_allclose(getattr(chunked, f), getattr(whole, f), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(chunked.valid, whole.valid)
    err = np.asarray(chunked.displacement).reshape(-1, 3) - shift
    # a trivial field (zeros, the unprocessed predictor) fails this: the shift is > 0.6 voxel
    assert np.sqrt(np.mean(err**2)) < 0.1


def test_grid_peaks_equal_the_public_kernels(rng):
    # chunks of unnormalised maps (only the peak values scaled) against whole-grid window
    # stacks through correlate_windows (normalised maps) and find_peaks
    a, b = particle_pair((48, 48, 40), np.array([0.7, 1.9, -1.2]), rng, density=0.02)
    a, b = jnp.asarray(a), jnp.asarray(b)
    grid = window_grid(a.shape, 16, 8)
    got = _peaks_on_grid(a, b, grid, 3, None, "gauss3", None, 2, False)
    ref = find_peaks(
        correlate_windows(extract_windows(a, grid), extract_windows(b, grid), ndim=3), ndim=3
    )
    np.testing.assert_array_equal(got.valid, ref.valid)
    assert bool(ref.valid.mean() > 0.9)
    # float32 rounding of the normalisation: a few ulps of the peak values and the 3-point fit
    for f in ("shift", "snr", "strength"):
        np.testing.assert_allclose(getattr(got, f), getattr(ref, f), rtol=1e-5, atol=1e-5)
