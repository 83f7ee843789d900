"""Batched FFT cross-correlation of window pairs (2D and 3D), normalised, optionally weighted.

Convention: ``corr[..., k]`` with the zero shift at index ``W // 2`` on every axis; a peak at
index ``p`` means ``win_b(x) ≈ win_a(x - s)`` with ``s = p - W // 2``, i.e. ``s`` is the
displacement from ``a`` to ``b`` (px, array-axis order). The correlation is circular (the FFT
wraps), as in standard FFT PIV; measurable shifts lie in ``[-W/2 + 1, W/2 - 2]`` (peaks on the
map border cannot be fitted and are flagged by ``find_peaks``).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

WEIGHTINGS = (None, "blackman")


def _profile(n: int, weighting: str | None) -> np.ndarray:
    """1D weight profile of one window axis (the weights are outer products of these)."""
    if weighting is None:
        return np.ones(n)
    if weighting != "blackman":
        raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
    # Symmetric Blackman taper, with the zero end points dropped (every pixel keeps some weight).
    return np.blackman(n + 2)[1:-1]


@functools.cache
def _weights(window: tuple[int, ...], weighting: str | None) -> np.ndarray | None:
    if weighting is None:
        return None
    w = np.ones((), np.float64)
    for n in window:
        w = np.multiply.outer(w, _profile(n, weighting))
    return w.astype(np.float32)


@functools.cache
def _checkerboard(window: tuple[int, ...]) -> np.ndarray:
    sign = np.ones((), np.float32)
    for k, n in enumerate(window):
        m = n // 2 + 1 if k == len(window) - 1 else n  # rfft halves the last axis
        sign = np.multiply.outer(sign, (-1.0) ** np.arange(m))
    return sign.astype(np.float32)


def window_weights(window: tuple[int, ...], weighting: str | None) -> np.ndarray | None:
    """Separable weighting applied to both windows before correlation (``None``: uniform)."""
    return _weights(tuple(int(n) for n in window), weighting)


@functools.cache
def _overlap(window: tuple[int, ...], weighting: str | None) -> np.ndarray:
    out = np.ones((), np.float64)
    for n in window:
        prof = _profile(n, weighting)
        full = np.correlate(prof, prof, mode="full")  # lags -(n-1) … n-1
        lags = np.arange(n) - n // 2  # the map's shift at each index
        out = np.multiply.outer(out, full[lags + n - 1] / full[n - 1])
    return out.astype(np.float32)


def pair_overlap(window: tuple[int, ...], weighting: str | None) -> np.ndarray:
    """Linear (non-circular) autocorrelation of the window weights at every map shift, 1 at zero
    shift (map convention of ``correlate_windows``).

    The correlation signal of a pattern shifted by ``s`` is this overlap times the pattern's own
    correlation: particle pairs are lost at the window edge (uniform windows: the factor
    ``Π (1 − |s_k|/W_k)``) and tapered by a weighting. The factor falls off from the centre, so it
    pulls a correlation peak towards zero shift; ``find_peaks(overlap=...)`` divides it out of the
    values it fits (Westerweel 1997), which removes that bias.
    """
    return _overlap(tuple(int(n) for n in window), weighting)


def _prepare(win: Float[ArrayLike, "..."], ndim: int, weights):
    axes = tuple(range(-ndim, 0))
    w = win - jnp.mean(win, axis=axes, keepdims=True)
    if weights is not None:
        w = w * weights.reshape((1,) * (w.ndim - ndim) + weights.shape)
    energy = jnp.sum(w * w, axis=axes)
    return jnp.fft.rfftn(w, axes=axes), energy


def correlate_raw(win_a, win_b, *, ndim: int = 2, weighting: str | None = None):
    """Unnormalised correlation maps of window pairs and the per-map normalisation factor:
    ``(corr, scale)`` with ``correlate_windows(...) == corr * scale[..., None, None]``
    (``scale`` = ``1 / sqrt(sum a'^2 * sum b'^2)``, 0 for textureless windows)."""
    window = tuple(win_a.shape[-ndim:])
    weights = window_weights(window, weighting)
    axes = tuple(range(-ndim, 0))
    fa, ea = _prepare(win_a.astype(jnp.float32), ndim, weights)
    fb, eb = _prepare(win_b.astype(jnp.float32), ndim, weights)
    batch = jnp.broadcast_shapes(fa.shape[:-ndim], fb.shape[:-ndim])
    fa = jnp.broadcast_to(fa, batch + fa.shape[-ndim:])
    fb = jnp.broadcast_to(fb, batch + fb.shape[-ndim:])
    prod = jnp.conj(fa) * fb
    if all(n % 2 == 0 for n in window):
        # fftshift folded into the spectrum: a shift by W/2 is a sign (-1)^k per axis.
        sign = _checkerboard(window)
        prod = prod * jnp.asarray(sign.reshape((1,) * (prod.ndim - ndim) + sign.shape))
        corr = jnp.fft.irfftn(prod, s=window, axes=axes)
    else:
        corr = jnp.fft.fftshift(jnp.fft.irfftn(prod, s=window, axes=axes), axes=axes)
    denom = jnp.sqrt(jnp.broadcast_to(ea, batch) * jnp.broadcast_to(eb, batch))
    scale = jnp.where(denom > 0, 1.0 / jnp.where(denom > 0, denom, 1.0), 0.0)
    return corr, scale


@eqx.filter_jit
def correlate_windows(
    win_a: Float[ArrayLike, "*batch_a *window"],
    win_b: Float[ArrayLike, "*batch_b *window"],
    *,
    ndim: int = 2,
    weighting: str | None = None,
    normalize: bool = True,
) -> Float[ArrayLike, "*batch *window"]:
    """Cross-correlation maps of window pairs (the last ``ndim`` axes are the window).

    The leading (batch) axes broadcast, so one reference stack ``(n, *W)`` correlates against
    ``(K, n, *W)`` perspectives in one call, with the reference FFT computed once. Windows are
    made zero-mean and (optionally) weighted; with ``normalize`` the map is divided by
    ``sqrt(sum a'^2 * sum b'^2)`` so an exact match peaks at 1 (maps of textureless windows
    are 0). All in float32; one batched ``rfftn``/``irfftn`` over all pairs.
    """
    if win_a.ndim < ndim or win_b.ndim < ndim:
        raise ValueError(
            f"windows need at least ndim={ndim} axes; got shapes {win_a.shape}, {win_b.shape}"
        )
    window = tuple(win_a.shape[-ndim:])
    if tuple(win_b.shape[-ndim:]) != window:
        raise ValueError(
            f"window shapes differ: {window} vs {tuple(win_b.shape[-ndim:])}; "
            "both stacks must use the same window size"
        )
    corr, scale = correlate_raw(win_a, win_b, ndim=ndim, weighting=weighting)
    if normalize:
        corr = corr * jnp.expand_dims(scale, tuple(range(-ndim, 0)))
    return corr
