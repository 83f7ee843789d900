"""Splitting merged fits (``track._split``): two particles on one line of sight 1 mm apart in
depth, fitted first as one (by SciPy, on the views less the other particles: twice the light, σ
barely wider), are split back into two near the truth; a single particle as bright (flagged by
the same intensity cull) is not split. Views and camera of ``test_track_shake.py``, 1 % noise of
a particle's peak."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from lffsi_jax.flow import RayProjector, particle_views
from lffsi_jax.optics import crop, imperx_b6620
from lffsi_jax.track import LocateSettings, ParticleFit
from lffsi_jax.track._shake import unmerged
from lffsi_jax.track._split import accepted, split_merged

CAM = crop(imperx_b6620(), 32, 32)  # 0.154 mm lenslets in object space
PROJ = RayProjector(CAM)
U = np.arange(-4.0, 5.0, 2.0, dtype=np.float32)
UV = np.stack(np.meshgrid(U, U, indexing="xy"), -1).reshape(-1, 2)  # 25 views
SIGMA, SHAPE, R = 0.8, (32, 32), 4
SINGLES = np.float32([[1.2, 1.0, 0.5], [-1.2, 1.1, -1.0], [1.1, -1.2, 2.0]])
BRIGHT = np.float32([0.3, 0.2, -0.5])  # one particle of twice the light
# the pair: on the centre view's line of sight through (−0.8, −0.9, 0.5), 1 mm apart in depth
# (its largest image separation, in the corner views, 0.33 px: well inside the 1-px duplicate
# rule); the line of sight tilts 0.003 mm per mm here
LOS = np.float32([-0.00313, -0.00352, 1.0])
PAIR = np.float32([-0.8, -0.9, 0.5]) + np.outer([0.5, -0.5], LOS).astype(np.float32)
REAL = np.concatenate([SINGLES, BRIGHT[None], PAIR])
LIGHT = np.float32([2.0, 2.0, 2.0, 4.0, 2.0, 2.0])
PEAK = 2.0 / (2 * np.pi * SIGMA**2)
NOISE = 0.01 * PEAK
OFF = np.float32([0.01, 0.0, 0.1])  # start of the single fits, mm off


def _views():
    v = np.asarray(particle_views(PROJ, UV, SHAPE, REAL, LIGHT, sigma_px=SIGMA, radius=R))
    return v + NOISE * np.random.default_rng(3).standard_normal(v.shape).astype(np.float32)


VIEWS = _views()


def _single_fit(others: np.ndarray, p0: np.ndarray) -> np.ndarray:
    """Least-squares fit (SciPy) of one particle (x, y, z, intensity, σ) to the views less the
    other particles ``others`` (rows of ``REAL``) rendered at the truth."""
    rest = VIEWS - np.asarray(
        particle_views(PROJ, UV, SHAPE, REAL[others], LIGHT[others], sigma_px=SIGMA, radius=R)
    )

    def miss(p):
        one = particle_views(
            PROJ, UV, SHAPE, np.float32(p[None, :3]), np.float32(p[3:4]), sigma_px=p[4], radius=R
        )
        return (np.asarray(one) - rest).ravel()

    return least_squares(miss, p0, x_scale=[0.01, 0.01, 0.3, 0.1, 0.01]).x


def test_split_recovers_a_pair_on_one_line_of_sight_and_keeps_a_single():
    merged = _single_fit([0, 1, 2, 3], np.r_[PAIR.mean(0) + OFF, 3.0, 0.9])
    bright = _single_fit([0, 1, 2, 4, 5], np.r_[BRIGHT + OFF, 3.0, 0.9])
    # fitted as one: all the pair's light, σ barely wider, half way between the two depths
    assert 3.8 < merged[3] < 4.2 and SIGMA < merged[4] < 1.02 * SIGMA, merged
    assert np.abs(merged[2] - PAIR[:, 2]).min() > 0.45
    rows = np.concatenate([np.c_[SINGLES, np.full(3, 2.0), np.full(3, SIGMA)], [bright, merged]])
    n = len(rows)
    fit = ParticleFit(
        rows[:, :3].astype(np.float32),
        rows[:, 3].astype(np.float32),
        rows[:, 4].astype(np.float32),
        np.tile(np.eye(3, dtype=np.float32) * 1e-4, (n, 1, 1)),
        np.zeros(n, np.float32),
        np.full(n, 25, np.int32),
        np.ones(n, bool),
    )
    settings = LocateSettings(max_intensity_ratio=1.5, split=True)
    flagged = np.flatnonzero(~unmerged(fit.intensity, 1.5))
    np.testing.assert_array_equal(flagged, [3, 4])  # the bright single and the merged pair
    halves, split = split_merged(VIEWS, UV, PROJ, fit, flagged, settings, reference=2.0)
    np.testing.assert_array_equal(split, [False, True])
    xyz, std = np.asarray(halves.xyz), np.asarray(halves.std())
    order = np.argsort(-xyz[:, 2])
    err = xyz[order] - PAIR
    # each half at its particle: within 4 of its own fitted 1σ (the pair's joint covariance;
    # measured: z errors 0.3–1σ of σ_z ≈ 0.03 mm), and far closer than the merged fit (0.5 mm)
    assert np.all(np.abs(err) <= 4 * std[order]), (err, std)
    assert np.abs(err[:, 2]).max() < 0.2
    # the light: its sum kept; the halves trade it (measured 1.53 / 2.47: anti-correlated along
    # one line of sight), each inside the single-particle band 2 / 1.5 … 2 × 1.5
    inten = np.asarray(halves.intensity)
    assert abs(inten.sum() - 4.0) < 0.2 and np.all((inten > 2 / 1.5) & (inten < 3.0)), inten


def test_f_test_against_hand_values():
    # rss drops 10× on 1225 pixels: split; a drop by the 5 parameters' own noise: not
    a = np.array
    assert accepted(a([1.0]), a([0.1]), a([1225]))[0]
    s2 = 1e-4  # pixel noise variance: the pair fits 5 more noise dimensions, rss1 − rss2 ≈ 5 s²
    assert not accepted(a([1215 * s2 + 5 * s2]), a([1215 * s2]), a([1225]))[0]
