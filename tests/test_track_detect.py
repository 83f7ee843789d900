"""Particle candidates from a MART volume (``track.detect_particles``): the maxima mask against
``scipy.ndimage.maximum_filter``, and sub-voxel positions of planted Gaussian blobs (elongated
in depth like MART particles) against their known centres."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.ndimage import maximum_filter

from lffsi_jax.flow import VolumeGrid
from lffsi_jax.track import LocateSettings, detect_particles
from lffsi_jax.track._detect import _peaks

GRID = VolumeGrid.from_bounds((-2.0, 2.0, -1.5, 1.5, -1.0, 1.0), 0.1)  # (20, 30, 40) voxels


def blobs(grid: VolumeGrid, xyz, amp, sigma_mm=(0.12, 0.12, 0.4)) -> np.ndarray:
    """Sum of axis-aligned Gaussian blobs at ``xyz (n, 3)`` mm, ``(nz, ny, nx)``."""
    c = np.asarray(grid.centres(), np.float64)
    d = (c[None] - np.asarray(xyz, np.float64)[:, None, None, None, :]) / np.asarray(sigma_mm)
    return np.einsum("n,nzyx->zyx", np.asarray(amp, float), np.exp(-0.5 * np.sum(d**2, -1)))


def well_separated(rng, n, lo, hi, gap):
    """``n`` points uniform in the box ``[lo, hi]``, every pair ≥ ``gap`` apart along x or y
    (rejection sampling)."""
    pts = []
    while len(pts) < n:
        p = rng.uniform(lo, hi)
        if all(np.any(np.abs(p - q)[:2] > gap) for q in pts):
            pts.append(p)
    return np.array(pts)


@given(seed=st.integers(0, 2**31 - 1), m=st.sampled_from([1, 2]), thr=st.floats(0.05, 0.9))
def test_peak_mask_matches_scipy(seed, m, thr):
    """Maxima of a random volume (many ties after rounding) = SciPy's maximum filter with a
    −∞ border, above the threshold fraction of the maximum."""
    v = np.round(np.random.default_rng(seed).random((9, 10, 11)) * 20).astype(np.float32)
    ref = (v == maximum_filter(v, size=2 * m + 1, mode="constant", cval=-np.inf)) & (
        v > thr * v.max()
    )
    got = np.asarray(_peaks(jnp.asarray(v), jnp.float32(thr), m))
    np.testing.assert_array_equal(got, ref)
    assert ref.any()


@given(seed=st.integers(0, 2**31 - 1))
def test_planted_blobs_found_at_subvoxel_precision(seed):
    rng = np.random.default_rng(seed)
    n = 8
    xyz = well_separated(rng, n, [-1.6, -1.1, -0.6], [1.6, 1.1, 0.6], 0.6)
    amp = rng.uniform(1.0, 3.0, n)
    got = detect_particles(blobs(GRID, xyz, amp), GRID, LocateSettings(threshold=0.2))
    assert got.shape == (n, 3)
    match = np.argmin(np.linalg.norm(got[:, None] - xyz[None], axis=-1), axis=1)
    np.testing.assert_array_equal(np.sort(match), np.arange(n))  # each blob found once
    err = np.abs(got - xyz[match])
    # a sampled Gaussian is a parabola in log: the three-point fit is exact up to the tails of
    # the other blobs (≥ 5σ away laterally) and float32 (measured ≤ 1e-6 mm)
    assert err.max() < 1e-4, err.max()
    # trivial answer (the peak voxel's centre) fails: errors of up to half a voxel (0.05 mm)
    centre = np.asarray(GRID.index_to_world(jnp.round(GRID.world_to_index(jnp.asarray(xyz)))))
    assert np.abs(centre - xyz).max() > 100 * 1e-4


def test_threshold_and_separation():
    xyz = np.array([[0.0, 0.0, 0.0], [0.31, 0.0, 0.0], [-1.0, 0.5, 0.2]])
    vol = blobs(GRID, xyz, [3.0, 2.0, 0.3], sigma_mm=(0.08, 0.08, 0.3))
    # the dim one (10 % of the max) falls under a 0.2 threshold
    assert len(detect_particles(vol, GRID, LocateSettings(threshold=0.2))) == 2
    assert len(detect_particles(vol, GRID, LocateSettings(threshold=0.05))) == 3
    # 3 voxels apart: within a 4-voxel separation only the brighter survives
    sep = detect_particles(vol, GRID, LocateSettings(threshold=0.2, min_separation_vox=4))
    assert len(sep) == 1 and np.abs(sep[0] - xyz[0]).max() < 0.02


def test_bad_volumes():
    s = LocateSettings()
    with pytest.raises(ValueError, match="grid"):
        detect_particles(np.ones((3, 4, 5)), GRID, s)
    with pytest.raises(ValueError, match="NaN"):
        detect_particles(np.full(GRID.shape, np.nan), GRID, s)
    with pytest.raises(ValueError, match="empty"):
        detect_particles(np.zeros(GRID.shape), GRID, s)
    with pytest.raises(ValueError, match="threshold"):
        LocateSettings(threshold=1.5)
