"""Per-lens microimage centres of a jittered hexagonal array (``lightfield._discs``, through
``fit_grid``) against the known centres of an independent white: discs drawn here in NumPy
(4×4 sub-pixel samples per pixel), overlapping neighbours' light adding, read + shot noise and
hot/dead pixels. The point-symmetry estimate alone measured 1.44× the true offsets on such an
array (RESULTS.md, "Calibration column, fourth pass"); the lattice model misses them whole."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax.lightfield import STATUS, fit_grid
from lffsi_jax.lightfield._discs import hex_neighbours

PITCH, RADIUS, N_S, N_T = 14.03, 0.496 * 14.03, 12, 10


def _white(rng, jitter=0.02):
    """(image, true centres (n_t, n_s, 2) px): discs of radius ``RADIUS`` about jittered
    hexagonal lattice points (odd rows half a pitch right), brightness 3000 ± 1 %."""
    t, s = np.mgrid[0:N_T, 0:N_S].astype(float)
    centres = np.stack([12.0 + PITCH * (s + 0.5 * (t % 2)), 12.0 + PITCH * np.sqrt(0.75) * t], -1)
    centres += np.clip(rng.standard_normal(centres.shape), -3, 3) * jitter * PITCH
    h, w = int(centres[..., 1].max() + 14), int(centres[..., 0].max() + 14)
    sub = (np.arange(4) + 0.5) / 4 - 0.5
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    img = np.zeros((h, w))
    gain = 3000.0 * (1 + 0.01 * rng.uniform(-1, 1, centres.shape[:2]))
    for dy in sub:
        for dx in sub:
            for (cx, cy), a in zip(centres.reshape(-1, 2), gain.reshape(-1), strict=True):
                img += a / 16 * (np.hypot(xx + dx - cx, yy + dy - cy) <= RADIUS)
    img = rng.poisson(img) + rng.normal(10.0, 2.0, img.shape)
    bad = rng.random(img.shape) < 1e-3
    img[bad] = np.where(rng.random(bad.sum()) < 0.5, 4095.0, 0.0)
    return img.astype(np.float32), centres


def test_hex_neighbours_are_the_six_nearest():
    t, s = np.mgrid[0:5, 0:6].astype(float)
    xy = np.stack([s + 0.5 * (t % 2), np.sqrt(0.75) * t], -1)
    nb, ok = hex_neighbours(5, 6)
    d = np.linalg.norm(xy[nb[..., 0], nb[..., 1]] - xy[:, :, None], axis=-1)
    assert np.allclose(d[ok], 1.0) and ok[2, 2].all() and not ok[0, 0].all()


@settings(deadline=None, max_examples=2)
@given(seed=st.integers(0, 2**31 - 1))
def test_jittered_hexagonal_per_lens_centres_follow_the_truth(seed):
    """2 % jitter (0.28 px RMS): measured − true < 0.04 px RMS per axis and the offsets'
    slope to the truth within 5 % of 1. Measured on two draws: 0.015–0.018 px, slope
    0.99–1.00; the symmetry estimate alone 0.15–0.22 px, slope 1.36–1.42 (the Table-1 render
    at 56×42 lenslets: 0.023 px and 0.99, against 0.18 px and 1.44)."""
    rng = np.random.default_rng(seed)
    img, truth = _white(rng)
    grid = fit_grid(img, np.full_like(img, 10.0), lattice="hexagonal")
    ok = np.asarray(grid.valid) & (np.asarray(grid.status) == STATUS.index("ok"))
    model = np.asarray(grid.model_centers())
    own = model + np.asarray(grid.residual)
    flat = truth.reshape(-1, 2)
    near = np.linalg.norm(model[..., None, :] - flat, axis=-1)
    true = flat[near.argmin(-1)]
    inner = ok & (near.min(-1) < 2.0)
    inner[[0, -1]] = False
    inner[:, [0, -1]] = False
    assert inner.sum() > 40
    err = (own - true)[inner]
    rms = np.sqrt(np.mean((err - err.mean(0)) ** 2, 0))
    off_t = (true - model)[inner]
    off_m = (own - model)[inner]
    off_t, off_m = off_t - off_t.mean(0), off_m - off_m.mean(0)
    slope = np.sum(off_m * off_t, 0) / np.sum(off_t**2, 0)
    assert np.all(rms < 0.04) and np.all(np.abs(slope - 1.0) < 0.05), (rms, slope)
