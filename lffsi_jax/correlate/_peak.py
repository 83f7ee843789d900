"""Correlation-peak location: integer peak, subpixel fits, peak-ratio SNR, validity flags.

Subpixel estimators (``subpixel=``):
  * ``"gauss3"``: 3-point Gaussian fit per axis (log-parabola through the peak and its two
    neighbours along that axis); falls back to a 3-point parabola where a value is <= 0.
  * ``"gauss9"`` (2D only): least-squares fit of ``ln c = a0 + a1 y + a2 x + a3 y² + a4 yx + a5 x²``
    to the 3×3 neighbourhood (Nobach & Honkanen 2005); falls back to ``gauss3`` where the
    neighbourhood has values <= 0 or the fitted quadric is not a maximum near the centre.
  * ``"parabolic"``: 3-point parabola per axis.

A peak on the border of the map (no neighbour on one side) cannot be fitted: it is flagged
invalid and its shift is NaN; so is a map whose peak is <= 0 (e.g. textureless windows).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import ArrayLike, Bool, Float

from lffsi_jax._types import NumArray

SUBPIXEL = ("gauss3", "gauss9", "parabolic")


class Peaks(NamedTuple):
    """Per-map peak results (leading batch shape ``*b``).

    shift: ``(*b, ndim)`` displacement from window a to window b, px, array-axis order; NaN
        where not ``valid``.
    snr: ``(*b,)`` peak ratio: highest peak / second-highest peak, i.e. the highest local
        maximum outside the exclusion box around the first (``inf`` where no positive one
        remains; 0 where invalid).
    strength: ``(*b,)`` correlation peak height (1 for an exact match with normalised maps).
    valid: ``(*b,)`` bool, the peak is interior, positive and the fit finite.
    """

    shift: Float[ArrayLike, "*b ndim"]
    snr: Float[ArrayLike, "*b"]
    strength: Float[ArrayLike, "*b"]
    valid: Bool[ArrayLike, "*b"]


@functools.cache
def _gauss9_pinv() -> np.ndarray:
    dy, dx = np.meshgrid([-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0], indexing="ij")
    dy, dx = dy.ravel(), dx.ravel()
    design = np.stack([np.ones(9), dy, dx, dy * dy, dy * dx, dx * dx], axis=1)
    return np.linalg.pinv(design).astype(np.float32)  # (6, 9)


def _row(values: NumArray, nbatch: int):
    return jnp.asarray(values, jnp.int32).reshape((1,) * nbatch + (-1,))


def _three_point(cm, c0, cp, method: str):
    """Subpixel offset from values at -1, 0, +1 (c0 the maximum); |offset| <= 0.5."""
    par_den = cm - 2.0 * c0 + cp
    par = jnp.where(par_den < 0, 0.5 * (cm - cp) / jnp.where(par_den < 0, par_den, -1.0), 0.0)
    if method == "parabolic":
        return jnp.clip(par, -0.5, 0.5)
    pos = (cm > 0) & (c0 > 0) & (cp > 0)
    lm, l0, lp = (jnp.log(jnp.where(pos, c, 1.0)) for c in (cm, c0, cp))
    g_den = lm - 2.0 * l0 + lp
    gauss = jnp.where(g_den < 0, 0.5 * (lm - lp) / jnp.where(g_den < 0, g_den, -1.0), 0.0)
    return jnp.clip(jnp.where(pos, gauss, par), -0.5, 0.5)


def _gauss9(
    nbhd: Float[ArrayLike, "*b 9"], fallback: Float[ArrayLike, "*b 2"]
) -> Float[ArrayLike, "*b 2"]:
    pos = jnp.all(nbhd > 0, axis=-1)
    lv = jnp.log(jnp.where(nbhd > 0, nbhd, 1.0))
    a = jnp.einsum("pk,...k->...p", jnp.asarray(_gauss9_pinv()), lv)
    hyy, hyx, hxx = 2.0 * a[..., 3], a[..., 4], 2.0 * a[..., 5]
    det = hyy * hxx - hyx * hyx
    ok = pos & (hyy < 0) & (det > 0)
    safe = jnp.where(ok, det, 1.0)
    # Solve H d = -g with g = (a1, a2).
    dy = (-a[..., 1] * hxx + a[..., 2] * hyx) / safe
    dx = (-a[..., 2] * hyy + a[..., 1] * hyx) / safe
    fit = jnp.stack([dy, dx], -1)
    ok = ok & jnp.all(jnp.abs(fit) <= 0.75, axis=-1)
    return jnp.where(ok[..., None], fit, fallback)


@eqx.filter_jit
def find_peaks(
    corr: Float[ArrayLike, "*b *window"],
    *,
    ndim: int = 2,
    subpixel: str = "gauss3",
    exclusion: int = 2,
    overlap: Float[ArrayLike, "*window"] | None = None,
) -> Peaks:
    """Locate the peak of each correlation map (zero shift at index ``W // 2``, see
    ``correlate_windows``); the last ``ndim`` axes are the map.

    ``exclusion``: half-width (px) of the box around the highest peak that is excluded when
    searching the second peak for the peak-ratio SNR.
    ``overlap``: optional ``window``-shaped map (``correlate.pair_overlap``) divided out of the
    neighbourhood values before the subpixel fit, which removes the pull of the window edge /
    weighting towards zero shift; the integer peak and the SNR use the raw map.
    """
    return locate_peaks(
        corr, None, ndim=ndim, subpixel=subpixel, exclusion=exclusion, overlap=overlap
    )


def unbias_overlap(overlap: NumArray, unbias: bool | Bool[ArrayLike, ""]):
    """The ``overlap`` argument of ``locate_peaks`` under an ``unbias`` switch.

    A Python bool chooses at trace time: the map, or None (two programs). A bool array (traced
    or not) gives the map where on and ones where off: dividing by 1 is exact, and on unit values
    the step to the larger corrected neighbour is a no-op (the raw maximum is the largest), so
    one program serves both settings with the same results as the static choice, bit for bit.
    """
    if isinstance(unbias, bool | np.bool_):
        return np.asarray(overlap, np.float32) if unbias else None
    return jnp.where(jnp.asarray(unbias, bool), jnp.asarray(overlap, jnp.float32), 1.0)


def _is_local_max(corr, ndim: int):
    """Map pixels not below any of their 3^ndim neighbours (outside the map counts as -inf);
    separable 3-px maximum filter, 2 maxima per axis."""
    m = corr
    for ax in range(corr.ndim - ndim, corr.ndim):
        pad = [(0, 0)] * corr.ndim
        pad[ax] = (1, 1)
        p = jnp.pad(m, pad, constant_values=-jnp.inf)
        n = m.shape[ax]
        left, mid, right = (lax.slice_in_dim(p, i, i + n, axis=ax) for i in range(3))
        m = jnp.maximum(jnp.maximum(left, mid), right)
    return corr >= m


def locate_peaks(corr, scale, *, ndim: int, subpixel: str, exclusion: int, overlap) -> Peaks:
    """``find_peaks`` of the maps ``corr * scale`` (``scale``: ``(*b,)`` non-negative factors, or
    ``None`` for 1), given the unscaled maps: the fits are ratio-invariant, so only the peak
    values are scaled."""
    if subpixel not in SUBPIXEL:
        raise ValueError(f"subpixel must be one of {SUBPIXEL}, got {subpixel!r}")
    if subpixel == "gauss9" and ndim != 2:
        raise ValueError("subpixel='gauss9' is 2D only; use 'gauss3' for 3D maps")
    if corr.ndim < ndim:
        raise ValueError(f"corr needs at least ndim={ndim} axes, got shape {corr.shape}")
    window = tuple(corr.shape[-ndim:])
    batch = corr.shape[:-ndim]
    size = int(np.prod(window))
    flat = corr.reshape(*batch, size)
    # argmax (first index in C order) in two levels: the maximum of every map row (a plain
    # reduction over the whole map), then the first row attaining the peak and the first column
    # of that row (small arrays). Several times faster on CPU than XLA's argmax or a where-min
    # over the whole map.
    nx = window[-1]
    rows = size // nx
    rowmax = jnp.max(flat.reshape(*batch, rows, nx), axis=-1)
    peak = jnp.max(rowmax, axis=-1)

    def first(x, target, n):  # first index along the last axis where x == target (n if none)
        ar = jnp.arange(n, dtype=jnp.int32).reshape((1,) * len(batch) + (n,))
        return jnp.min(jnp.where(x == target[..., None], ar, n), axis=-1)

    irow = jnp.minimum(
        first(rowmax, peak, rows), rows - 1
    )  # all-NaN map: any index (flagged below)
    row = jnp.take_along_axis(flat, irow[..., None] * nx + _row(np.arange(nx), len(batch)), axis=-1)
    imax = irow * nx + jnp.minimum(first(row, peak, nx), nx - 1)
    strides = np.cumprod((1, *window[::-1]))[:-1][::-1]  # C-order strides, per axis
    idx = [(imax // int(strides[k])) % window[k] for k in range(ndim)]

    if overlap is not None and tuple(overlap.shape) != window:
        raise ValueError(f"overlap must have the map shape {window}, got {tuple(overlap.shape)}")

    def fit(idx):
        """Subpixel offsets around integer peak ``idx`` and the 3-point values per axis."""
        # Neighbour gather: indices clipped into range (border peaks are flagged, never used).
        cl = [jnp.clip(idx[k], 1, window[k] - 2) for k in range(ndim)]
        centre = sum(cl[k] * int(strides[k]) for k in range(ndim))

        def gather(offs):
            at = centre[..., None] + _row(offs, len(batch))
            vals = jnp.take_along_axis(flat, at, axis=-1)
            return (
                vals
                if overlap is None
                else vals / jnp.asarray(overlap, jnp.float32).reshape(-1)[at]
            )

        if subpixel == "gauss9":
            offs = np.array(
                [
                    dy * int(strides[0]) + dx * int(strides[1])
                    for dy in (-1, 0, 1)
                    for dx in (-1, 0, 1)
                ]
            )
            nbhd = gather(offs)
            three = [
                (nbhd[..., 1], nbhd[..., 4], nbhd[..., 7]),
                (nbhd[..., 3], nbhd[..., 4], nbhd[..., 5]),
            ]
            g3 = jnp.stack([_three_point(*three[k], "gauss3") for k in range(2)], -1)
            return _gauss9(nbhd, g3), three
        offs = np.array([[-int(strides[k]), 0, int(strides[k])] for k in range(ndim)]).ravel()
        nb = gather(offs)
        three = [(nb[..., 3 * k], nb[..., 3 * k + 1], nb[..., 3 * k + 2]) for k in range(ndim)]
        return jnp.stack([_three_point(*three[k], subpixel) for k in range(ndim)], -1), three

    interior = jnp.ones(batch, bool)
    for k in range(ndim):  # a raw maximum on the border stays flagged, whatever the step below does
        interior = interior & (idx[k] > 0) & (idx[k] < window[k] - 1)
    frac, three = fit(idx)
    if overlap is not None:
        # The raw map's maximum may sit one px short of the corrected one: step to the larger
        # corrected neighbour and fit again.
        step = [jnp.where(cp > c0, 1, jnp.where(cm > c0, -1, 0)) for cm, c0, cp in three]
        idx = [jnp.clip(idx[k] + step[k], 0, window[k] - 1) for k in range(ndim)]
        frac, _ = fit(idx)
    for k in range(ndim):
        interior = interior & (idx[k] > 0) & (idx[k] < window[k] - 1)
    integer = jnp.stack([idx[k] - window[k] // 2 for k in range(ndim)], -1).astype(jnp.float32)
    shift = integer + frac

    # Second peak: highest local maximum outside a (2*exclusion+1)^ndim box around the first.
    # Only maxima count: the plain highest value outside the box lies on the flank of a peak
    # broader than the box (speckles of 5–9 px: ratio ≈ 2 for a clean single match).
    box = None
    for k in range(ndim):
        shp = [1] * (len(batch) + ndim)
        shp[len(batch) + k] = window[k]
        coord = jnp.arange(window[k], dtype=jnp.int32).reshape(shp)
        nk = jnp.abs(coord - idx[k].reshape(*batch, *([1] * ndim))) <= exclusion
        box = nk if box is None else box & nk
    near = box | ~_is_local_max(corr, ndim)
    second = jnp.max(jnp.where(near, -jnp.inf, corr), axis=tuple(range(-ndim, 0)))
    if scale is not None:
        peak, second = peak * scale, second * scale

    valid = interior & (peak > 0) & jnp.all(jnp.isfinite(shift), axis=-1)
    snr = jnp.where(second > 0, peak / jnp.where(second > 0, second, 1.0), jnp.inf)
    snr = jnp.where(valid, snr, 0.0)
    shift = jnp.where(valid[..., None], shift, jnp.nan)
    return Peaks(shift, snr, peak, valid)
