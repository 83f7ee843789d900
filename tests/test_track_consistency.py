"""Temporal consistency of tracks (``track._consistency``): a point off its track's polynomial
by far more than the per-frame scatter is dropped, points inside the scatter are kept, and the
scatter estimate matches the noise drawn."""

from __future__ import annotations

import numpy as np

from lffsi_jax.track import TrackSettings, link_tracks
from lffsi_jax.track._consistency import drop_outliers, scatter, track_residuals

F = 6  # frames


def _quadratic_tracks(rng, n=200, noise=(0.01, 0.01, 0.05), curve=0.02):
    t = np.arange(F, dtype=float)[None, :, None]
    p0 = rng.uniform(-3, 3, (n, 1, 3))
    v = np.array([0.2, -0.1, 0.05]) + rng.uniform(-0.02, 0.02, (n, 1, 3))
    a = rng.uniform(-curve, curve, (n, 1, 3))
    truth = p0 + v * t + 0.5 * a * t**2
    return truth, truth + rng.normal(0, noise, truth.shape)


def test_scatter_matches_the_noise(rng):
    _, noisy = _quadratic_tracks(rng)
    got = scatter(track_residuals(noisy, 2))
    # 200 tracks × 6 frames (1200 correlated residuals, 600 dof); a MAD-based σ has ≈ 7 %
    # standard error there: 20 % bounds; raw residuals (≈ √(3/6) = 0.71 × the noise) fail
    np.testing.assert_allclose(got, [0.01, 0.01, 0.05], rtol=0.2)


def test_outliers_dropped_inliers_kept(rng):
    _, noisy = _quadratic_tracks(rng)
    bad = rng.choice(len(noisy), 20, replace=False)
    frames = rng.integers(0, F, 20)
    # 20 σ in z: ≥ 8 σ standardised at an end point (leverage ≤ 0.82 for 6 frames, degree 2)
    noisy[bad, frames, 2] += rng.choice([-1, 1], 20) * 1.0
    pos, dropped = drop_outliers(noisy, 2, 4.0)
    gone = ~np.all(np.isfinite(pos), axis=-1)
    inner = (frames > 0) & (frames < F - 1)
    assert np.all(gone[bad, frames][inner]), "an outlier inside a track was kept"
    # an end point's outlier is nearly tied with its neighbour's residual (measured 7.9 vs
    # 8.1 σ): the neighbour may go first; at least half of those still go
    assert gone[bad, frames][~inner].mean() >= 0.5
    # inliers beyond 4 σ: ≈ 6e-5 per point; at most one mistaken neighbour per outlier
    assert dropped <= 2 * 20 and gone.sum() == dropped
    assert drop_outliers(noisy, 2, 0.0)[1] == 0  # off
    # trivial answers fail: the untouched input keeps the outliers
    assert np.all(np.isfinite(noisy[bad, frames]))


def test_linked_tracks_lose_the_outliers(rng):
    # straight tracks, lines predicted (order 1): the linking keeps all 30 whole
    _, noisy = _quadratic_tracks(rng, n=30, noise=(0.005, 0.005, 0.02), curve=0.0)
    noisy[3, 2, 2] += 0.2  # 10 σ, within the search radius (0.3 mm): linked, then dropped
    positions = [noisy[:, t] for t in range(F)]
    kept = link_tracks(positions, TrackSettings(order=1, outlier_sigma=4.0))
    off = link_tracks(positions, TrackSettings(order=1))
    assert kept.n_tracks == off.n_tracks == 30
    hit = np.isclose(off.position[:, 2, 2], noisy[3, 2, 2])
    assert hit.sum() == 1 and np.isnan(kept.position[hit, 2]).all()
    assert np.isfinite(kept.position).all(axis=-1).sum() == F * 30 - 1
