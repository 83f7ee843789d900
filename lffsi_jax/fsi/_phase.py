"""Dominant frequency of a surface point's motion and phase averaging into N bins."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float, Int

from lffsi_jax._types import FloatLike


@jax.jit
def amplitude_spectrum(
    trace: Float[ArrayLike, " T"], dt: FloatLike
) -> tuple[Float[ArrayLike, " F"], Float[ArrayLike, " F"]]:
    """One-sided amplitude spectrum of a time trace (mean removed, Hann window, amplitude
    normalised so a pure sinusoid of amplitude A peaks near A).

    Returns (frequency Hz, amplitude)."""
    n = trace.shape[0]
    x = trace - jnp.mean(trace)
    w = 0.5 - 0.5 * jnp.cos(2 * jnp.pi * jnp.arange(n) / n)
    spec = jnp.abs(jnp.fft.rfft(x * w)) * 2 / jnp.sum(w)
    return jnp.fft.rfftfreq(n, dt).astype(jnp.float32), spec.astype(jnp.float32)


@jax.jit
def dominant_frequency(trace: Float[ArrayLike, " T"], dt: FloatLike) -> Float[ArrayLike, ""]:
    """Frequency (Hz) of the largest non-DC peak of the amplitude spectrum of ``trace``
    (samples every ``dt`` s), refined between bins by a parabola through the log amplitudes
    (exact for a Gaussian peak, the shape a Hann-windowed sinusoid nearly has); a peak next to
    the DC bin is not refined (its neighbour holds the negative-frequency image)."""
    if trace.ndim != 1 or trace.shape[0] < 4:
        raise ValueError(f"trace must be 1D with at least 4 samples, got shape {trace.shape}")
    f, a = amplitude_spectrum(trace, dt)
    k = jnp.argmax(a.at[0].set(-1.0))
    km, kp = jnp.clip(k - 1, 0, a.shape[0] - 1), jnp.clip(k + 1, 0, a.shape[0] - 1)
    la, lb, lc = (jnp.log(jnp.maximum(a[i], 1e-30)) for i in (km, k, kp))
    den = la - 2 * lb + lc
    delta = jnp.where(
        (km > 0) & (km < k) & (kp > k) & (den < 0),  # not against the DC image
        0.5 * (la - lc) / jnp.where(den < 0, den, -1.0),
        0.0,
    )
    return (f[k] + jnp.clip(delta, -0.5, 0.5) * (f[1] - f[0])).astype(jnp.float32)


@jax.jit
def phase_of(
    trace: Float[ArrayLike, " T"], times: Float[ArrayLike, " T"], frequency: FloatLike
) -> Float[ArrayLike, ""]:
    """Phase (cycles, in [0, 1)) at t = 0 of the fundamental ``frequency`` in ``trace``: the
    trace ≈ mean + A cos(2π(f t + φ)), so φ is where phase 0 (the trace's maximum) falls."""
    c = jnp.sum((trace - jnp.mean(trace)) * jnp.exp(-2j * jnp.pi * frequency * times))
    return jnp.mod(jnp.angle(c) / (2 * jnp.pi), 1.0)


@jax.jit
def phase_bins(
    times: Float[ArrayLike, " T"],
    frequency: FloatLike,
    n_bins: int | Int[ArrayLike, ""],
    phase0: FloatLike = 0.0,
) -> Int[ArrayLike, " T"]:
    """Phase bin (0 … n_bins−1) of each time (s): phase = frac(f t + phase0), bins of width 1/n_bins
    centred on k/n_bins (bin 0 holds phases within ±½ bin of 0)."""
    phase = jnp.mod(frequency * times + phase0 + 0.5 / n_bins, 1.0)
    return jnp.clip(jnp.floor(phase * n_bins).astype(jnp.int32), 0, n_bins - 1)


@partial(jax.jit, static_argnames="n_bins")
def phase_average(
    fields: Float[ArrayLike, "T ..."], bins: Int[ArrayLike, " T"], n_bins: int
) -> tuple[Float[ArrayLike, "n_bins ..."], Int[ArrayLike, "n_bins ..."]]:
    """NaN-aware mean of ``fields`` over the frames of each phase bin; returns (mean, count).
    Bins with no finite sample are NaN."""
    if bins.shape != fields.shape[:1]:
        raise ValueError(
            f"bins {bins.shape} must have one entry per frame of fields {fields.shape}"
        )
    ok = jnp.isfinite(fields)
    s = jax.ops.segment_sum(jnp.where(ok, fields, 0.0), bins, num_segments=n_bins)
    n = jax.ops.segment_sum(ok.astype(jnp.int32), bins, num_segments=n_bins)
    return jnp.where(n > 0, s / jnp.maximum(n, 1), jnp.nan), n
