"""Lenslet grids of independent whites drawn here in NumPy (4×4 sub-pixel samples per pixel,
overlapping neighbours' light adding, read + shot noise, hot/dead pixels) with jittered lenses
of ±5–10 % per-lens brightness (transmission): the lattice model against the nominal lattice,
per-lens centres (``lightfield._discs`` for hexagonal arrays, point symmetry for rectangular
ones) against the true centres. The point-symmetry estimate alone measured 1.44× the true
offsets on a hexagonal array (RESULTS.md, "Calibration column, fourth pass"); the rule that
fitted only lenslets within 5 % of their brightest neighbour kept none at a 5 % spread ("only 0
fully lit lenslets", fifth pass)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax.lightfield import STATUS, fit_grid
from lffsi_jax.lightfield._discs import hex_neighbours

PITCH, RADIUS, N_S, N_T = 14.03, 0.496 * 14.03, 12, 10


def _white(rng, kind, *, jitter=0.02, gain_std=0.0):
    """(image, true centres, nominal centres (n_t, n_s, 2) px): discs of radius ``RADIUS`` about
    lattice points (hexagonal: odd rows half a pitch right) jittered by ``jitter`` pitch (σ per
    axis, truncated at 3σ), brightness 3000 × (1 + ``gain_std`` z) per lens (z truncated at 3σ).
    The image size follows the nominal lattice only (one shape per kind: one compilation)."""
    t, s = np.mgrid[0:N_T, 0:N_S].astype(float)
    row = PITCH * (np.sqrt(0.75) if kind == "hexagonal" else 1.0)
    shift = 0.5 * (t % 2) if kind == "hexagonal" else 0.0
    nominal = np.stack([12.0 + PITCH * (s + shift), 12.0 + row * t], -1)
    centres = nominal + np.clip(rng.standard_normal(nominal.shape), -3, 3) * jitter * PITCH
    h, w = int(nominal[..., 1].max() + 15), int(nominal[..., 0].max() + 15)
    sub = (np.arange(4) + 0.5) / 4 - 0.5
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    img = np.zeros((h, w))
    z = np.clip(rng.standard_normal(centres.shape[:2]), -3, 3)
    gain = 3000.0 * (1 + gain_std * z)
    for dy in sub:
        for dx in sub:
            for (cx, cy), a in zip(centres.reshape(-1, 2), gain.reshape(-1), strict=True):
                img += a / 16 * (np.hypot(xx + dx - cx, yy + dy - cy) <= RADIUS)
    img = rng.poisson(img) + rng.normal(10.0, 2.0, img.shape)
    bad = rng.random(img.shape) < 1e-3
    img[bad] = np.where(rng.random(bad.sum()) < 0.5, 4095.0, 0.0)
    return img.astype(np.float32), centres, nominal


def _affine(truth, nominal):
    """The least-squares affine lattice through the true centres (NumPy lstsq; the lattice
    coordinates from the nominal centres): its centre for every lenslet (n_t, n_s, 2)."""
    q = (nominal - nominal[0, 0]).reshape(-1, 2) / PITCH
    a = np.column_stack([np.ones(len(q)), q])
    coef = np.linalg.lstsq(a, truth.reshape(-1, 2), rcond=None)[0]
    return (a @ coef).reshape(truth.shape)


def _surrounded(ok, kind):
    """Lenslets whose every neighbour (four, or six on a hexagonal array) is ``ok``: the
    array's last row and column see no lens beyond them (the drawn array ends inside the image;
    a dim lens there, −12 %, moved 0.5 px in the hexagonal per-lens fit: not scored here)."""
    n_t, n_s = ok.shape
    if kind == "hexagonal":
        nb, exists = hex_neighbours(n_t, n_s)
        return (ok[nb[..., 0], nb[..., 1]] & exists).all(-1)
    p = np.pad(ok, 1)
    return p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]


def _compare(grid, truth, nominal):
    """(lattice model − the true centres' affine lattice RMS px, per-lens − true centre RMS per
    axis px, slope of the measured per-lens offsets to the true ones per axis) over the inner ok
    lenslets."""
    ok = np.asarray(grid.valid) & (np.asarray(grid.status) == STATUS.index("ok"))
    model = np.asarray(grid.model_centers())
    own = model + np.asarray(grid.residual)
    near = np.linalg.norm(model[..., None, :] - nominal.reshape(-1, 2), axis=-1)
    pick = near.argmin(-1)
    true, nom = truth.reshape(-1, 2)[pick], _affine(truth, nominal).reshape(-1, 2)[pick]
    inner = ok & (near.min(-1) < 2.0) & _surrounded(ok, grid.kind)
    assert inner.sum() > 40
    lattice = np.sqrt(np.mean(np.sum((model - nom)[inner] ** 2, -1)))
    err = (own - true)[inner]
    rms = np.sqrt(np.mean((err - err.mean(0)) ** 2, 0))
    off_t, off_m = (true - model)[inner], (own - model)[inner]
    off_t, off_m = off_t - off_t.mean(0), off_m - off_m.mean(0)
    return lattice, rms, np.sum(off_m * off_t, 0) / np.sum(off_t**2, 0)


def test_hex_neighbours_are_the_six_nearest():
    t, s = np.mgrid[0:5, 0:6].astype(float)
    xy = np.stack([s + 0.5 * (t % 2), np.sqrt(0.75) * t], -1)
    nb, ok = hex_neighbours(5, 6)
    d = np.linalg.norm(xy[nb[..., 0], nb[..., 1]] - xy[:, :, None], axis=-1)
    assert np.allclose(d[ok], 1.0) and ok[2, 2].all() and not ok[0, 0].all()


@settings(deadline=None, max_examples=2)
@given(seed=st.integers(0, 2**31 - 1), gain_std=st.sampled_from([0.05, 0.1]))
def test_jittered_hexagonal_per_lens_centres_follow_the_truth(seed, gain_std):
    """2 % jitter (0.28 px RMS), ±5 / 10 % per-lens gain: per-lens − true < 0.04 px RMS per axis,
    the offsets' slope to the truth within 5 % of 1, the lattice model within 0.1 px RMS of the
    true centres' affine lattice. Measured (4 draws, 5 / 10 %): per-lens 0.014–0.033 px, slope
    0.99–1.00, lattice 0.05–0.08 px (its fit to the core lenslets only; without jitter the model
    is 0.02–0.03 px from the truth); the symmetry estimate alone 0.15–0.22 px, slope 1.36–1.42
    (Table-1 render at 56×42 lenslets: 0.023 px and 0.99, against 0.18 px and 1.44). Before the
    fifth pass: "only 0 fully lit lenslets", no lattice."""
    rng = np.random.default_rng(seed)
    img, truth, nominal = _white(rng, "hexagonal", gain_std=gain_std)
    grid = fit_grid(img, np.full_like(img, 10.0), lattice="hexagonal")
    lattice, rms, slope = _compare(grid, truth, nominal)
    assert lattice < 0.1 and np.all(rms < 0.04), (lattice, rms)
    assert np.all(np.abs(slope - 1.0) < 0.05), slope


@pytest.mark.parametrize("gain_std", [0.05, 0.1])
def test_rectangular_grid_with_per_lens_gains(gain_std, rng):
    """±5 / 10 % per-lens gain, 2 % jitter, rectangular: the lattice model within 0.1 px RMS of
    the true centres' affine lattice and the point-symmetry per-lens centres within 0.06 px RMS
    per axis of the true ones, slope within 10 % of 1. Measured (2 draws each): per-lens
    0.035–0.045 px, slope 1.05–1.08, lattice 0.046–0.060 px (without jitter the model is
    0.005–0.011 px from the truth). Before: "only 0 fully lit lenslets", no lattice."""
    img, truth, nominal = _white(rng, "rectangular", gain_std=gain_std)
    grid = fit_grid(img, np.full_like(img, 10.0), lattice="rectangular")
    lattice, rms, slope = _compare(grid, truth, nominal)
    assert lattice < 0.1 and np.all(rms < 0.06), (lattice, rms)
    assert np.all(np.abs(slope - 1.0) < 0.1), slope
