"""Depth-robust track fits (``_robust.py``, ``TrackSettings(robust_depth=)``): a point 10σ off
its track's depth leaves the robust velocity within 2σ of the truth where the plain local fit
is pulled off; on noise-free polynomial tracks the robust fit is the plain one (hypothesis)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lffsi_jax.track import Tracks, TrackSettings, link_tracks
from lffsi_jax.track._robust import depth_fit, depth_weights
from lffsi_jax.track._velocity import local_fit, velocity_variance

F = 8
SIG = 0.01  # mm, every point's 1σ in depth (laterally a tenth)


def _quadratic(rng, n):
    """(n, F, 3) mm: quadratic tracks of random start, velocity and acceleration, and their
    true velocity half-way between frames (n, F - 1, 3) mm/frame."""
    p0 = rng.uniform(-1, 1, (n, 1, 3))
    v = rng.uniform(-0.3, 0.3, (n, 1, 3))
    a = rng.uniform(-0.02, 0.02, (n, 1, 3))
    t = np.arange(F)[None, :, None]
    tc = (np.arange(F - 1) + 0.5)[None, :, None]
    return p0 + v * t + 0.5 * a * t**2, v + a * tc


def test_robust_velocity_holds_a_point_ten_sigma_off_in_depth(rng):
    n = 40
    pos, vel = _quadratic(rng, n)
    sig = np.broadcast_to([0.1 * SIG, 0.1 * SIG, SIG], pos.shape).copy()
    pos = pos + rng.normal(size=pos.shape) * sig
    pos[:, 1, 2] += 10 * SIG * rng.choice([-1, 1], n)  # one point per track off in depth
    centres = np.arange(F - 1) + 0.5
    plain = local_fit(pos, centres)[1][..., 2]
    w = depth_weights(pos, sig, 2)
    robust = local_fit(pos, centres, weight=w)[1][..., 2]
    sd = np.sqrt(velocity_variance(pos, sig, centres)[..., 2])  # each fit's own 1σ
    sd_r = np.sqrt(velocity_variance(pos, sig, centres, weight=w)[..., 2])
    near = [2]  # the pair (2, 3): its window (frames 1–4) leans most on frame 1 (τ = −1.5)
    plain_in = np.abs(plain - vel[..., 2])[:, near] <= 2 * sd[:, near]
    robust_in = np.abs(robust - vel[..., 2])[:, near] <= 2 * sd_r[:, near]
    assert robust_in.mean() >= 0.9, robust_in.mean()
    assert plain_in.mean() <= 0.1, plain_in.mean()  # the old code fails
    assert np.mean(w[:, 1] == 0.0) >= 0.9 and np.all(w[:, 1] < 0.5)  # Tukey: left out
    assert np.median(w[:, [0, 2, 3, 4, 5, 6, 7]]) > 0.9
    # far from the outlier the two agree within a fraction of the 1σ
    far = np.abs(robust - plain)[:, [6]] <= 0.5 * sd[:, [6]]
    assert far.mean() >= 0.9


def test_robust_scale_is_the_tracks_own(rng):
    """σ mis-stated 5× too small: the track's own scatter sets the scale, so the good points
    keep their weight and only the outlier goes."""
    true, _ = _quadratic(rng, 30)
    pos = true.copy()
    pos[..., 2] += rng.normal(size=pos.shape[:2]) * SIG
    pos[:, 5, 2] += 12 * SIG
    w, fitted, u = depth_fit(pos, np.full(pos.shape, SIG / 5), 2)
    assert np.all(w[:, 5] == 0.0)
    assert np.all(np.abs(fitted[:, 5] - true[:, 5, 2]) < 3 * SIG)  # the track's depth there
    assert np.mean(w[:, [0, 1, 2, 3, 4, 6, 7]] > 0.5) > 0.9
    assert np.median(np.abs(u[:, [0, 1, 2, 3, 4, 6, 7]])) < 1.0


@given(
    length=st.sampled_from([5, 6, 8]),
    gap=st.sampled_from([None, 2]),
    degree=st.sampled_from([0, 1, 2]),
    with_sigma=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_robust_fit_is_the_plain_one_on_noise_free_polynomials(
    length, gap, degree, with_sigma, seed
):
    rng = np.random.default_rng(seed)
    n = 6
    t = np.arange(F, dtype=float)[None, :, None]
    c = rng.uniform(-1, 1, (3, n, 1, 3)) * np.array([1.0, 0.3, 0.02])[:, None, None, None]
    pos = sum(c[k] * t**k for k in range(degree + 1)) * np.ones((n, F, 3))
    pos[:, length:] = np.nan
    if gap is not None:
        pos[:, gap] = np.nan
    sig = np.where(np.isfinite(pos), rng.uniform(0.001, 0.05, pos.shape), np.nan)
    sig = sig if with_sigma else None
    plain = Tracks(pos, np.full(F, n), sigma=sig)
    robust = Tracks(pos, np.full(F, n), sigma=sig, weight=depth_weights(pos, sig, 2))
    for a, b in zip(plain.pair_points(), robust.pair_points(), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-7, atol=1e-9)
    if with_sigma:
        np.testing.assert_allclose(robust.pair_variance(), plain.pair_variance(), rtol=0.05)


def test_linking_carries_the_robust_weights(rng):
    pos, _ = _quadratic(rng, 5)
    pos = pos * np.array([0.2, 0.2, 1.0]) + np.arange(5)[:, None, None] * np.array([1, 0, 0])
    frames = [pos[:, t] for t in range(F)]
    sig = [np.full((5, 3), SIG) for _ in range(F)]
    on = link_tracks(frames, TrackSettings(robust_depth=True), sigmas=sig)
    assert on.weight is not None and on.weight.shape == on.position.shape[:2]
    assert link_tracks(frames, TrackSettings(), sigmas=sig).weight is None  # off by default
    assert on.subset(np.array([0, 1])).weight.shape == (2, F)
    with pytest.raises((ValueError, TypeError), match=r"robust_depth|TrackSettings"):
        TrackSettings(robust_depth="yes")  # the annotation hook (TypeError) or the check
    with pytest.raises(ValueError, match="weights"):
        Tracks(on.position, on.n_detected, weight=np.ones(3))
