"""Normalised median test (Westerweel & Scarano 2005) and outlier replacement, 2D and 3D.

For each vector ``u0`` and each component, with ``u_i`` its valid neighbours in the 3^d - 1
neighbourhood (the grid border has fewer), ``u_m = median(u_i)`` and ``r_m = median|u_i - u_m|``,
the normalised residual is ``|u0 - u_m| / (r_m + eps)``; the vector residual is the Euclidean
norm over components, and the vector is an outlier where it exceeds ``threshold``. A vector
with no valid neighbour cannot be tested and is kept.
"""

from __future__ import annotations

import functools
import itertools

import equinox as eqx
import jax.numpy as jnp
from jax import lax
from jaxtyping import ArrayLike, Bool, Float

from lffsi_jax._types import FloatLike


@functools.cache
def _network(n: int) -> tuple[tuple[int, int], ...]:
    """Batcher odd-even merge-sort comparators for ``n`` (a power of two) keys."""
    pairs = []
    p = 1
    while p < n:
        k = p
        while k >= 1:
            for j in range(k % p, n - k, 2 * k):
                for i in range(min(k, n - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return tuple(pairs)


@eqx.filter_jit
def nanmedian(x: Float[ArrayLike, "... m"]) -> Float[ArrayLike, "..."]:
    """Median over the last (short) axis ignoring NaNs (NaN where all are NaN).

    For up to 8 values (the 2D neighbourhood) a sorting network of elementwise min/max, fused
    by XLA and far faster on CPU than a sort; a sort for more (3D: 26 neighbours).
    """
    m = x.shape[-1]
    count = jnp.sum(~jnp.isnan(x), axis=-1)
    lo, hi = (count - 1) // 2, count // 2
    filled = jnp.where(jnp.isnan(x), jnp.inf, x)
    if m > 8:  # 3D (26 neighbours): a network this size compiles slowly; sort instead
        srt = jnp.sort(filled, axis=-1)
        vlo = jnp.take_along_axis(srt, jnp.clip(lo, 0, m - 1)[..., None], axis=-1)[..., 0]
        vhi = jnp.take_along_axis(srt, jnp.clip(hi, 0, m - 1)[..., None], axis=-1)[..., 0]
        return jnp.where(count > 0, 0.5 * (vlo + vhi), jnp.nan)
    n = 1 << max(m - 1, 0).bit_length()
    keys = [filled[..., i] for i in range(m)]
    keys += [jnp.full(x.shape[:-1], jnp.inf, x.dtype)] * (n - m)
    for i, j in _network(n):
        keys[i], keys[j] = jnp.minimum(keys[i], keys[j]), jnp.maximum(keys[i], keys[j])
    vlo = sum(jnp.where(lo == k, keys[k], 0.0) for k in range(m))
    vhi = sum(jnp.where(hi == k, keys[k], 0.0) for k in range(m))
    return jnp.where(count > 0, 0.5 * (vlo + vhi), jnp.nan)


def neighbours(field: Float[ArrayLike, "*grid c"], ndim: int) -> Float[ArrayLike, "*grid c m"]:
    """The ``m = 3^ndim - 1`` neighbours of every grid point (NaN beyond the grid)."""
    pad = [(1, 1)] * ndim + [(0, 0)]
    p = jnp.pad(field, pad, constant_values=jnp.nan)
    shape = field.shape[:ndim]
    out = []
    for off in itertools.product((-1, 0, 1), repeat=ndim):
        if all(o == 0 for o in off):
            continue
        sl = tuple(slice(1 + o, 1 + o + n) for o, n in zip(off, shape, strict=True))
        out.append(p[sl])
    return jnp.stack(out, -1)


def _masked(field, valid):
    if valid is None:
        return field
    return jnp.where(valid[..., None], field, jnp.nan)


def normalized_median_test(
    field: Float[ArrayLike, "*grid c"],
    valid: Bool[ArrayLike, "*grid"] | None = None,
    *,
    eps: FloatLike = 0.1,
    threshold: FloatLike = 2.0,
) -> tuple[Bool[ArrayLike, "*grid"], Float[ArrayLike, "*grid"]]:
    """Outlier flags and normalised residuals of a vector field.

    field: ``(*grid, c)`` vectors on a regular ``ndim = field.ndim - 1`` grid (px); NaN or
        ``valid == False`` entries are excluded as neighbours and reported as outliers.
    eps: the expected noise level (px) of the correlation, 0.1 px by default.
    Returns ``(outlier, residual)``; residual is NaN where it cannot be computed. ``eps`` and
    ``threshold`` are traced (new values do not recompile).
    """
    if field.ndim - 1 not in (1, 2, 3):
        raise ValueError(
            f"field must be (*grid, components) with a 1-3-D grid, got shape {field.shape}"
        )
    return _median_test(
        field, valid, jnp.asarray(eps, jnp.float32), jnp.asarray(threshold, jnp.float32)
    )


@eqx.filter_jit
def _median_test(field, valid, eps, threshold):
    ndim = field.ndim - 1
    f = _masked(field, valid)
    nb = neighbours(f, ndim)
    med = nanmedian(nb)
    rm = nanmedian(jnp.abs(nb - med[..., None]))
    r = jnp.sqrt(jnp.sum(((f - med) / (rm + eps)) ** 2, axis=-1))
    usable = jnp.all(jnp.isfinite(f), axis=-1)
    outlier = jnp.where(jnp.isfinite(r), r > threshold, False) | ~usable
    return outlier, r


@eqx.filter_jit
def replace_outliers(
    field: Float[ArrayLike, "*grid c"],
    valid: Bool[ArrayLike, "*grid"],
    *,
    n_iter: int = 4,
) -> tuple[Float[ArrayLike, "*grid c"], Bool[ArrayLike, "*grid"]]:
    """Replace invalid vectors by the median of their valid neighbours.

    Repeated ``n_iter`` times (a bounded ``fori_loop``) so clusters of outliers fill in from
    their edges; vectors filled in one sweep count as valid neighbours in the next.
    Returns ``(filled, filled_ok)``: ``filled_ok`` is False where no value could be found
    (those entries are NaN), True elsewhere.
    """
    ndim = field.ndim - 1
    f = _masked(field, valid)

    def sweep(_, f):
        ok = jnp.all(jnp.isfinite(f), axis=-1)
        med = nanmedian(neighbours(f, ndim))
        return jnp.where(ok[..., None], f, med)

    f = lax.fori_loop(0, n_iter, sweep, f)
    return f, jnp.all(jnp.isfinite(f), axis=-1)
