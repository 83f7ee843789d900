"""3D PIV of light-field-like volumes: particles elongated along z (MART on a plenoptic camera
gives a depth s.d. of 1.6–3.4 mm against 0.2 mm laterally) and the ideal-solution helper."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from lffsi_jax.flow import FlowSettings, VolumeGrid, ideal_field, particle_volume, volume_piv

GRID = VolumeGrid.from_bounds((-6, 6, -4, 4, -6, 6), 0.25)  # 48 × 32 × 48 voxels


@pytest.fixture(scope="module")
def positions():
    rng = np.random.default_rng(4)
    return rng.uniform([-6.5, -4.5, -6.5], [6.5, 4.5, 6.5], (330, 3)).astype(np.float32)


def _elongated(p):
    return gaussian_filter(
        np.asarray(particle_volume(GRID, jnp.asarray(p))), (8.0, 0.0, 0.0)
    )  # σ_z 2 mm


@pytest.mark.parametrize("shift", [(0.3, 0.0, 0.0), (0.0, 0.2, 0.0)])
def test_lateral_shift_of_elongated_particles_reads_no_depth_motion(positions, shift):
    """A pure lateral shift must not read as depth motion. With the overlap correction the flat
    z profile of the correlation peak turned into a slope: w = +0.24 mm after two passes
    (``unbias=True``); the 3D default (off) reads |w| < 0.01 mm."""
    d = np.asarray(shift, np.float32)
    f = volume_piv(
        jnp.asarray(_elongated(positions)),
        jnp.asarray(_elongated(positions + d)),
        GRID,
        (24, 16),
        (12, 12),
    )
    v = np.asarray(f.velocity)[1:-1, 1:-1, 1:-1].reshape(-1, 3)
    # lateral components: 4 mm windows of ≈ 13 particles each, 1 % of the shift + 5 mm/1000
    np.testing.assert_allclose(np.nanmedian(v[:, :2], 0), d[:2], atol=0.01)
    assert abs(np.nanmedian(v[:, 2])) < 0.01 and np.nanpercentile(np.abs(v[:, 2]), 90) < 0.03


def test_ideal_flow_recovers_a_uniform_displacement(positions):
    """The ideal solution (PIV of volumes of the true particles) of a uniform displacement is that
    displacement to within the peak locking of its small particle images (σ 0.6 voxel, 3×3×3:
    up to ≈ 0.05 voxel = 0.0125 mm; measured 0.006 mm)."""
    d = np.array([0.12, -0.05, 0.2], np.float32)
    settings = FlowSettings((-6, 6, -4, 4, -6, 6), 0.25, windows=(24, 16), overlaps=(12, 12))
    v = np.asarray(ideal_field(positions, positions + d, settings).velocity)[
        1:-1, 1:-1, 1:-1
    ].reshape(-1, 3)
    np.testing.assert_allclose(np.median(v, 0), d, atol=0.0125)
    assert np.all(np.isfinite(v))
