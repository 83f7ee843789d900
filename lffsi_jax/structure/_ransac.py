"""RANSAC line through the origin: disparity d_k ≈ m · b_k over the views k of one window.

The disparity of a surface point between the centre view and view k is proportional to the
aperture displacement of view k (paper Eq. 2), with one slope m per point (both components
share it), and zero for the centre view itself, so the line has no intercept. Each hypothesis
is the slope of one randomly drawn valid view, ``m = d·b / b·b``; the hypothesis with the most
views within ``threshold`` (microlens units, 2D distance) wins (ties: the smaller inlier
residual sum), and its inliers are refitted by least squares and re-classified twice.

Hypotheses are a fixed number drawn with an explicit PRNG key (``vmap`` over hypotheses), so
the cost is static; vmap the function over windows.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Bool, Float, PRNGKeyArray

from lffsi_jax._types import FloatLike


class LineFit(NamedTuple):
    """Result of :func:`ransac_slope` (leading batch shape ``*b`` when vmapped).

    slope: ``m`` with d ≈ m·b (microlens units per unit of b). inliers: ``(k,)`` bool.
    n_inliers: number of inliers. fraction: inliers / usable views (``valid``, finite, b ≠ 0):
    the share of the views that passed the SNR filter which agree with the line.
    rms: RMS 2D residual |d − m b| over the inliers, microlens units. ok: at least
    ``min_inliers`` inliers with a finite slope.
    """

    slope: Float[ArrayLike, ""]
    inliers: Bool[ArrayLike, " k"]
    n_inliers: Float[ArrayLike, ""]
    fraction: Float[ArrayLike, ""]
    rms: Float[ArrayLike, ""]
    ok: Bool[ArrayLike, ""]


def _ls_slope(d, b, w):
    num = jnp.sum(w * jnp.sum(d * b, -1))
    den = jnp.sum(w * jnp.sum(b * b, -1))
    return jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), jnp.nan)


def _residual(d, b, m):
    return jnp.linalg.norm(d - m * b, axis=-1)


@eqx.filter_jit
def _draw(key: PRNGKeyArray, logits: Float[ArrayLike, " k"], n: int):
    """``jax.random.categorical(key, logits, shape=(n,))`` bit for bit (argmax of Gumbel noise
    plus the logits), with the noise drawn as one flat vector: vmapped over windows, the 2-D
    draw compiles ~8× slower on XLA CPU (4.0 vs 0.5 s of CPU at 32 × 12), the same bits."""
    k = logits.shape[0]
    u = jax.random.uniform(key, (n * k,), minval=jnp.finfo(jnp.float32).tiny, maxval=1.0)
    return jnp.argmax(-jnp.log(-jnp.log(u.reshape(n, k))) + logits[None, :], axis=-1)


def ransac_slope(
    d: Float[ArrayLike, "k 2"],
    b: Float[ArrayLike, "k 2"],
    valid: Bool[ArrayLike, " k"],
    key: PRNGKeyArray,
    *,
    threshold: FloatLike = 0.2,
    n_hypotheses: int = 32,
    min_inliers: int = 3,
) -> LineFit:
    """Robust slope of ``d ≈ m · b`` through the origin for one point.

    Args:
        d: disparities of the k views, microlens units (NaN allowed where not ``valid``).
        b: aperture displacements of the views (mm, or the (u, v) offsets, px), (k, 2).
        valid: views whose disparity may be used (e.g. SNR above threshold).
        key: PRNG key for drawing the hypotheses.
        threshold: inlier distance |d − m b|, microlens units (paper: 0.2).
        n_hypotheses: number of one-view hypotheses (static).
        min_inliers: fewer inliers than this flag the fit (``ok`` False).
    """
    if d.ndim != 2 or d.shape[-1] != 2 or b.shape != d.shape or valid.shape != d.shape[:1]:
        raise ValueError(
            f"need d (k, 2), b (k, 2), valid (k,); got {d.shape}, {b.shape}, {valid.shape}"
        )
    usable = valid & jnp.all(jnp.isfinite(d), -1) & (jnp.sum(b * b, -1) > 0)
    d = jnp.where(usable[:, None], d, 0.0)
    logits = jnp.where(usable, 0.0, -jnp.inf)
    # all views unusable: draw uniformly (the fit is flagged below)
    logits = jnp.where(jnp.any(usable), logits, 0.0)
    picks = _draw(key, logits, n_hypotheses)
    bb = jnp.sum(b * b, -1)
    slopes = jnp.sum(d[picks] * b[picks], -1) / jnp.where(bb[picks] > 0, bb[picks], 1.0)

    def score(m):
        r = _residual(d, b, m)
        inl = usable & (r < threshold)
        return jnp.sum(inl), jnp.sum(jnp.where(inl, r, 0.0))

    counts, sums = jax.vmap(score)(slopes)
    best = jnp.lexsort((sums, -counts))[0]
    m = slopes[best]
    for _ in range(2):  # refit on the inliers, re-classify
        inl = usable & (_residual(d, b, m) < threshold)
        m_new = _ls_slope(d, b, inl.astype(d.dtype))
        m = jnp.where(jnp.sum(inl) > 0, m_new, m)
    r = _residual(d, b, m)
    inl = usable & (r < threshold)
    n = jnp.sum(inl).astype(d.dtype)
    rms = jnp.sqrt(jnp.sum(jnp.where(inl, r * r, 0.0)) / jnp.maximum(n, 1.0))
    ok = (n >= min_inliers) & jnp.isfinite(m)
    n_usable = jnp.sum(usable).astype(d.dtype)
    return LineFit(m, inl, n, n / jnp.maximum(n_usable, 1.0), rms, ok)
