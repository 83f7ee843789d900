"""fsi recomposition, phase and continuity against analytic signals and fields."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lffsi_jax.fsi import (
    amplitude_spectrum,
    continuity_w,
    dominant_frequency,
    envelope,
    height_at,
    mask_behind,
    phase_average,
    phase_bins,
    phase_of,
    surface_velocity,
    time_trace,
)


def _plane(x, y):
    return 10.0 + 0.3 * x - 0.2 * y


def test_height_at_reproduces_a_plane_and_marks_outside():
    xs, ys = np.linspace(-5, 5, 21), np.linspace(-4, 4, 17)
    h = _plane(*np.meshgrid(xs, ys)).astype(np.float32)
    xq, yq = np.linspace(-4.9, 6.0, 12), np.linspace(-3.3, 3.7, 9)
    got = np.asarray(
        height_at(
            jnp.asarray(h), jnp.asarray(xs), jnp.asarray(ys), jnp.asarray(xq), jnp.asarray(yq)
        )
    )
    want = _plane(*np.meshgrid(xq, yq))
    inside = xq <= 5.0
    # bilinear interpolation is exact for a plane; float32 rounding of ~10 mm values: 1e-5 mm
    np.testing.assert_allclose(got[:, inside], want[:, inside], atol=2e-5)
    assert np.all(np.isnan(got[:, ~inside]))


def test_mask_behind_removes_exactly_the_voxels_beyond_the_surface(rng):
    z = np.linspace(0, 10, 11).astype(np.float32)
    height = rng.uniform(2, 8, (5, 6)).astype(np.float32)
    height[0, 0] = np.nan  # no surface measured here: keep the whole column
    vel = rng.normal(size=(11, 5, 6, 3)).astype(np.float32)
    masked, fluid = mask_behind(jnp.asarray(vel), jnp.asarray(z), jnp.asarray(height))
    want = ~(z[:, None, None] > height[None])
    want[:, 0, 0] = True
    np.testing.assert_array_equal(np.asarray(fluid), want)
    np.testing.assert_array_equal(np.asarray(masked)[want], vel[want])
    assert np.all(np.isnan(np.asarray(masked)[~want]))
    with pytest.raises(ValueError, match="height_at"):
        mask_behind(jnp.asarray(vel), jnp.asarray(z[:-1]), jnp.asarray(height))


def test_surface_velocity_matches_derivative_of_sinusoid():
    f, dt, a = 12.5, 1e-3, 3.0
    t = np.arange(200) * dt
    h = 15 + a * np.sin(2 * np.pi * f * t)
    got = np.asarray(surface_velocity(jnp.asarray(h, jnp.float32), dt))
    want = a * 2 * np.pi * f * np.cos(2 * np.pi * f * t)
    # central differences: error ≈ v·(ωdt)²/6 = 235·(0.0785)²/6 ≈ 0.24 mm/s inside;
    # float32 h / (2dt): ~0.01
    np.testing.assert_allclose(got[1:-1], want[1:-1], atol=0.3)
    # second-order one-sided at the ends: error ≈ v·(ωdt)²/3 ≈ 0.5 mm/s
    np.testing.assert_allclose(got[[0, -1]], want[[0, -1]], atol=1.0)
    # exact for a linear motion (second-order differences of a line), all frames
    np.testing.assert_allclose(
        np.asarray(surface_velocity(jnp.asarray(2.5 * t, jnp.float32), dt)), 2.5, rtol=1e-3
    )


def test_envelope_and_time_trace_of_a_travelling_wave():
    xs, ys = np.linspace(0, 40, 81), np.linspace(-5, 5, 11)
    t = np.arange(32) / 100.0
    amp = 0.5 + 0.05 * xs  # growing amplitude along the chord
    h = (
        amp[None, None]
        * np.sin(2 * np.pi * (12.5 * t[:, None, None] - xs[None, None] / 30.0))
        * np.ones((1, 11, 1))
    )
    h = h.astype(np.float32)
    lo, hi, _ = (np.asarray(a) for a in envelope(jnp.asarray(h)))
    # 32 samples over 4 periods (8 per period, phase-locked):
    # the max sampled |sin| ≥ cos(π/8)=0.92 of amp
    assert np.all(hi[0] <= amp + 1e-5) and np.all(hi[0] >= 0.92 * amp)
    np.testing.assert_allclose(lo, -hi, atol=0.1 * amp.max())
    tr = np.asarray(
        time_trace(jnp.asarray(h), jnp.asarray(xs), jnp.asarray(ys), 0.75, x_le=0.0, length=40.0)
    )
    want = (0.5 + 0.05 * 30) * np.sin(2 * np.pi * (12.5 * t - 1.0))
    np.testing.assert_allclose(tr, want, atol=1e-5)  # x = 30 mm is a grid node: exact up to float32


@given(f=st.floats(5.0, 40.0), phase=st.floats(0.0, 1.0))
def test_dominant_frequency_of_a_sinusoid(f, phase):
    dt, n = 1 / 400.0, 256
    t = np.arange(n) * dt
    trace = 2.0 + 1.5 * np.cos(2 * np.pi * (f * t + phase))
    got = float(dominant_frequency(jnp.asarray(trace, jnp.float32), dt))
    # bin width 1.5625 Hz;
    # Hann + log-parabola interpolation is within ~2 % of a bin for a clean tone
    assert abs(got - f) < 0.05 * (1 / (n * dt))
    ph = float(phase_of(jnp.asarray(trace, jnp.float32), jnp.asarray(t, jnp.float32), got))
    # phase from the fundamental's Fourier coefficient;
    # leakage of a non-integer cycle count: 0.05 cycles
    assert min(abs(ph - phase % 1), 1 - abs(ph - phase % 1)) < 0.05


def test_flag_tip_frequency_12p5_hz_with_noise(rng):
    dt, n = 1 / 100.0, 100
    t = np.arange(n) * dt
    trace = 3.0 * np.sin(2 * np.pi * 12.5 * t) + 0.2 * rng.standard_normal(n)
    got = float(dominant_frequency(jnp.asarray(trace, jnp.float32), dt))
    assert (
        abs(got - 12.5) < 0.1
    )  # 1 Hz bins, 12.5 Hz is mid-bin: parabola interpolation of a Hann peak
    _f, a = (np.asarray(v) for v in amplitude_spectrum(jnp.asarray(trace, jnp.float32), dt))
    assert abs(a.max() - 3.0) < 0.6  # Hann scalloping mid-bin: ≤ 15 % low


def test_one_period_in_eight_frames_is_12p5_hz():
    t = (
        np.arange(8) / 100.0
    )  # one period of the default run (16 frames at 100 Hz, plate at 12.5 Hz)
    trace = 15 - 3 * np.cos(2 * np.pi * 12.5 * t)
    assert float(dominant_frequency(jnp.asarray(trace, jnp.float32), 0.01)) == pytest.approx(
        12.5, abs=1e-4
    )


def test_phase_average_recovers_the_phase_locked_field(rng):
    f, n_bins, dt = 12.5, 8, 1 / 100.0
    t = np.arange(64) * dt  # 8 frames per period: every bin gets 8 frames
    bins = np.asarray(phase_bins(jnp.asarray(t, jnp.float32), f, n_bins))
    np.testing.assert_array_equal(bins, np.arange(64) % 8)
    base = rng.normal(size=(n_bins, 4, 5)).astype(np.float32)
    fields = base[bins] + 0.1 * rng.standard_normal((64, 4, 5)).astype(np.float32)
    fields[3, 0, 0] = np.nan  # a masked vector is ignored, not averaged as 0
    mean, count = (
        np.asarray(a) for a in phase_average(jnp.asarray(fields), jnp.asarray(bins), n_bins)
    )
    assert count[3, 0, 0] == 7 and count[0, 1, 1] == 8
    # noise 0.1 averaged over 8 samples: std 0.035, 5σ bound
    np.testing.assert_allclose(mean, base, atol=0.18)


@pytest.mark.parametrize("start", ["first", "last"])
def test_continuity_w_against_analytic_incompressible_field(start):
    # u = A sin(a x) g(z), g = cos(b z); ∂w/∂z = −A a cos(a x) g(z)
    #   →  w = −A a cos(a x) (sin(b z) − sin(b z0)) / b
    a, b, amp = 0.5, 0.4, 2.0
    x, z = np.linspace(-6, 6, 61), np.linspace(-4, 4, 41)
    zz, _yy, xx = np.meshgrid(z, np.zeros(3), x, indexing="ij")
    u = amp * np.sin(a * xx) * np.cos(b * zz)
    z0 = z[0] if start == "first" else z[-1]
    want = -amp * a * np.cos(a * xx) * (np.sin(b * zz) - np.sin(b * z0)) / b
    got = np.asarray(
        continuity_w(
            jnp.asarray(u, jnp.float32), float(x[1] - x[0]), float(z[1] - z[0]), start=start
        )
    )
    # errors: central differences (a dx)²/6 ≈ 4e-3 relative, one-sided edges
    # (a² dx/2 ≈ 0.025 of |∂u/∂x|) and trapezoid (b dz)²·L/12; max |w| ≈ 3.6
    interior = np.abs(got - want)[:, :, 1:-1]
    assert interior.max() < 0.02 * np.abs(want).max()
    assert np.abs(got - want).max() < 0.06 * np.abs(want).max()
    w0 = np.full((3, 61), 0.7, np.float32)
    shifted = np.asarray(
        continuity_w(jnp.asarray(u, jnp.float32), 0.2, 0.2, w0=jnp.asarray(w0), start=start)
    )
    np.testing.assert_allclose(shifted - got, 0.7, atol=1e-5)  # boundary value adds a constant
