"""Multipass PIV on synthetic particle images with known displacement, 2D and 3D, vs OpenPIV."""

from __future__ import annotations

import contextlib
import io

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lffsi_jax.correlate import (
    correlate_windows,
    extract_windows,
    find_peaks,
    piv2d,
    piv3d,
    piv_stack,
    window_grid,
)
from lffsi_jax.correlate._testing import lamb_oseen, particle_pair


def _tg(amp, lam):
    """Taylor–Green cells (px): smooth, divergence-free, both components vary on both axes."""
    k = 2 * np.pi / lam

    def f(p):
        y, x = p[..., 0], p[..., 1]
        return np.stack(
            [-amp * np.cos(k * x) * np.sin(k * y), amp * np.sin(k * x) * np.cos(k * y)], -1
        )

    return f


def _rms(res, field):
    err = np.asarray(res.displacement) - field(np.asarray(res.positions, np.float64))
    return float(np.sqrt(np.mean(err**2)))


def test_uniform_subpixel_shifts_bias_and_rms(rng):
    # d = 2 px, 0.05 particles/px, 32×32 windows (final passes), uniform random shifts
    errs = []
    for _ in range(6):
        shift = rng.uniform(-3.0, 3.0, 2)
        a, b = particle_pair((160, 160), shift, rng, diameter=2.0, density=0.05)
        res = piv2d(jnp.asarray(a), jnp.asarray(b), (32, 32, 32), (16, 16, 16))
        assert np.all(np.asarray(res.valid))
        errs.append(np.asarray(res.displacement).reshape(-1, 2) - shift)
    errs = np.concatenate(errs)
    bias, rms = np.abs(errs.mean(0)), np.sqrt(np.mean(errs**2))
    print(f"bias {bias} px, rms {rms:.4f} px")
    # acceptance: bias and RMS below 0.03 px (measured ≈ 0.005 / 0.015 px)
    assert np.all(bias < 0.03) and rms < 0.03


def _peak_locking(diameter, rng, n_frac=16):
    """Peak-locking error of plain FFT correlation + 3-point Gaussian fit (single pass, no
    deformation), px: the RMS over true subpixel shifts f in [0, 1) of the mean error after
    removing its linear trend in f (the in-plane loss-of-pairs bias, which is not locking)."""
    g = window_grid((256, 256), 32, 16)
    fs = np.linspace(0.0, 1.0, n_frac, endpoint=False)
    curve = []
    for f in fs:
        a, b = particle_pair((256, 256), np.array([f, 0.0]), rng, diameter=diameter, density=0.05)
        pk = find_peaks(
            correlate_windows(
                extract_windows(jnp.asarray(a), g), extract_windows(jnp.asarray(b), g)
            )
        )
        curve.append(np.nanmean(np.asarray(pk.shift)[..., 0]) - f)
    design = np.stack([np.ones_like(fs), fs], 1)
    resid = np.asarray(curve) - design @ np.linalg.lstsq(design, np.asarray(curve), rcond=None)[0]
    return float(np.sqrt(np.mean(resid**2))), np.asarray(curve)


def test_peak_locking_grows_for_small_particles(rng):
    pl2, _ = _peak_locking(2.0, rng)
    pl1, curve1 = _peak_locking(1.0, rng)
    print(
        f"peak-locking error: d=2 px {pl2:.4f} px, d=1 px {pl1:.4f} px; "
        f"d=1 curve {np.round(curve1, 3)}"
    )
    # under-resolved particles (d = 1 px) lock the fit towards whole pixels (measured ≈ 4×
    # the d = 2 px value); bounded well inside the half pixel (< 0.1 px)
    assert pl1 > 2.0 * pl2 and pl1 < 0.1


def _smooth_texture(seed, shape=(96, 96)):
    rng = np.random.default_rng(seed)
    spec = np.fft.fft2(rng.normal(size=shape))
    ky, kx = np.meshgrid(np.fft.fftfreq(shape[0]), np.fft.fftfreq(shape[1]), indexing="ij")
    spec *= np.exp(-(kx**2 + ky**2) * (2 * np.pi * 0.7) ** 2 / 2)  # Gaussian blur, σ = 0.7 px
    return spec, ky, kx


@given(seed=st.integers(0, 10_000), sy=st.floats(-5.0, 5.0), sx=st.floats(-5.0, 5.0))
def test_property_shift_of_random_texture_recovered(seed, sy, sx):
    spec, ky, kx = _smooth_texture(seed)
    a = np.real(np.fft.ifft2(spec)).astype(np.float32)
    # exact band-limited (periodic) shift by (sy, sx): b(x) = a(x - s)
    b = np.real(np.fft.ifft2(spec * np.exp(-2j * np.pi * (ky * sy + kx * sx)))).astype(np.float32)
    res = piv2d(jnp.asarray(a), jnp.asarray(b), (32, 32), (16, 16))
    err = np.asarray(res.displacement).reshape(-1, 2) - [sy, sx]
    # two passes with deformation: the residual shift is ~0, so the subpixel fit is unbiased;
    # the spread left (median 0.01-0.03 px over seeds) is the random error of 32² windows of
    # this texture: 0.05 px bounds it
    assert np.median(np.abs(err)) < 0.05


def test_3d_integer_shift_recovered_exactly(rng):
    vol = rng.random((32, 32, 32)).astype(np.float32)
    shift = (3, -5, 2)
    rolled = np.roll(vol, shift, axis=(0, 1, 2))
    # one window = the whole (periodic) volume: circular correlation of an exact copy, so the
    # peak sits on the shift with symmetric neighbours and the subpixel offset is exactly 0
    # (periodic data lose no pairs at the window edge; the overlap correction is off in 3D)
    res = piv3d(jnp.asarray(vol), jnp.asarray(rolled), (32,), (0,))
    np.testing.assert_allclose(np.asarray(res.displacement).reshape(3), shift, atol=1e-5)
    assert bool(np.asarray(res.valid).all()) and float(res.strength.reshape(())) > 0.999


def test_3d_multipass_particles(rng):
    shift = np.array([1.6, -2.3, 0.7])
    a, b = particle_pair((40, 40, 40), shift, rng, diameter=2.5, density=0.02)
    res = piv3d(jnp.asarray(a), jnp.asarray(b), (16, 16), (8, 8))
    err = np.asarray(res.displacement).reshape(-1, 3) - shift
    print(f"3D multipass: bias {err.mean(0)}, rms {np.sqrt(np.mean(err**2)):.4f} voxel")
    # 16³ windows with ~80 particles: random error of a few hundredths of a voxel. Measured
    # (seeds 0–2): bias ≤ 0.022, RMS 0.021–0.025 voxel without the overlap correction (the 3D
    # default), ≤ 0.036 / 0.026–0.032 with it: for small particle images it does not help in 3D.
    assert np.all(np.abs(err.mean(0)) < 0.045) and np.sqrt(np.mean(err**2)) < 0.06


def test_multipass_beats_single_pass_on_vortex(rng):
    # same shapes/configs as other tests in this file: compiled once
    field = lamb_oseen((80.0, 80.0), core=32.0, peak=3.0)
    a, b = particle_pair((160, 160), field, rng)
    single = piv2d(jnp.asarray(a), jnp.asarray(b), (32,), (16,))
    multi = piv2d(jnp.asarray(a), jnp.asarray(b), (32, 32, 32), (16, 16, 16))
    r1, rm = _rms(single, field), _rms(multi, field)
    print(f"Lamb–Oseen rms: single pass {r1:.4f} px, multipass {rm:.4f} px")
    # window deformation removes the in-window gradient bias (measured 0.22 -> 0.08 px)
    assert rm < 0.5 * r1


def _openpiv_windef(a, b, windows, overlaps):
    from openpiv import windef

    s = windef.PIVSettings()
    s.windowsizes, s.overlap, s.num_iterations = windows, overlaps, len(windows)
    s.show_plot = s.save_plot = False
    with contextlib.redirect_stdout(io.StringIO()):
        x, y, u, v, _ = windef.simple_multipass(a, b, s)[:5]
    return x, y, u, v


def test_rms_not_worse_than_openpiv(rng):
    pytest.importorskip("openpiv")
    field = _tg(3.0, 512.0)
    h, w = 256, 384
    a, b = particle_pair((h, w), field, rng)
    x, y, u, v = _openpiv_windef(a, b, (64, 32, 16), (32, 16, 8))
    # OpenPIV returns y flipped upwards (y_img = H - y) and v = -dy
    truth = field(np.stack([h - y, x], -1).astype(np.float64))
    rms_openpiv = float(np.sqrt(np.mean((-v - truth[..., 0]) ** 2 + (u - truth[..., 1]) ** 2) / 2))
    ours = piv2d(jnp.asarray(a), jnp.asarray(b), (64, 32, 16), (32, 16, 8))
    rms_ours = _rms(ours, field)
    print(f"rms ours {rms_ours:.4f} px, OpenPIV windef {rms_openpiv:.4f} px")
    assert rms_ours <= rms_openpiv


def test_stack_matches_pairwise(rng):
    ref, _ = particle_pair((96, 96), np.zeros(2), rng)
    shifts = [np.array([0.4, -1.2]), np.array([2.3, 0.7]), np.array([-1.5, -0.3])]
    stack = np.stack([particle_pair((96, 96), s, rng)[1] for s in shifts])
    out = piv_stack(jnp.asarray(ref), jnp.asarray(stack), (32, 32), (16, 16), batch_size=2)
    assert out.displacement.shape == (3, 5, 5, 2)
    for k in range(3):
        one = piv2d(jnp.asarray(ref), jnp.asarray(stack[k]), (32, 32), (16, 16))
        np.testing.assert_allclose(
            np.asarray(out.displacement[k]), np.asarray(one.displacement), atol=1e-5
        )


def test_textureless_and_bad_input():
    blank = jnp.zeros((160, 160))
    res = piv2d(blank, blank, (32,), (16,))
    # no texture: nothing valid, nothing NaN passed on as a value
    assert not np.any(np.asarray(res.valid)) and np.all(np.isfinite(np.asarray(res.displacement)))
    with pytest.raises(ValueError, match="same shape"):
        piv2d(blank, jnp.zeros((160, 161)), (32,), (16,))
    with pytest.raises(ValueError, match="fit"):
        piv2d(blank, blank, (256,), (64,))
    with pytest.raises(ValueError, match="one entry per pass"):
        piv2d(blank, blank, (32, 16), (16,))
