"""First-pass predictor from all views at once: a sweep of the disparity slope.

Every view of a surface point is displaced from the reference along its own line, d_k = m·(u_k,
v_k) (the bundle's model, ``ransac_slope``), with one slope m per point (its depth). Per window
of the first pass, the sweep adds the correlation maps of all K views, each read where slope m
puts it, and keeps the m of the largest sum; the predictor of view k is then m·(u_k, v_k).

Why: the first pass of window-deformation PIV correlates undeformed windows, so it finds a
view's displacement only while it is well inside the window (a quarter of it, less with the
Blackman weighting). On the 40-row half-pitch views of a hexagonal camera the outer views of a
plate at −20 mm are displaced by 7 rows and 12 columns on the (32, 64) first-pass windows: 75 %
of their first-pass vectors were more than 2 px off (64 % of all views; RESULTS.md, "Far plates
on hexagonal cameras"), and after the later passes still 25 % of all. In the sum over views the
right slope collects the peak of every view while a wrong one collects noise, so the maximum
stays where it belongs far beyond the range of a single view's peak.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, ArrayLike, Float

from lffsi_jax._types import FloatLike
from lffsi_jax.correlate import (
    WindowGrid,
    correlate_windows,
    extract_at,
    extract_windows,
    find_peaks,
    pair_overlap,
)

MIN_OVERLAP = 0.1  # the window-overlap factor divided out, at least (noise gain ≤ 10×)
GATE = 1.5  # px: a view's fine-stage peak farther than this from m0·c_k is not used
MIN_VIEWS = 8  # fewer gated views than this: the coarse slope is kept


def _sample(corr, pts):
    """Bilinear samples of maps ``corr`` (*g, h, w) at map points ``pts`` (n, 2) (row, col),
    edge-clamped: (*g, n)."""
    h, w = corr.shape[-2:]
    y = jnp.clip(pts[:, 0], 0.0, h - 1.0)
    x = jnp.clip(pts[:, 1], 0.0, w - 1.0)
    y0 = jnp.clip(jnp.floor(y).astype(jnp.int32), 0, h - 2)
    x0 = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, w - 2)
    lead = (1,) * (corr.ndim - 2)
    fy, fx = (y - y0).reshape(*lead, -1), (x - x0).reshape(*lead, -1)
    c00, c01 = corr[..., y0, x0], corr[..., y0, x0 + 1]
    c10, c11 = corr[..., y0 + 1, x0], corr[..., y0 + 1, x0 + 1]
    return (1 - fy) * ((1 - fx) * c00 + fx * c01) + fy * ((1 - fx) * c10 + fx * c11)


def slope_sweep(
    reference: Float[ArrayLike, "T S"],
    views: Float[ArrayLike, "K _T _S"],  # validated by measure_disparities
    uv: Float[ArrayLike, "K 2"],
    grid: WindowGrid,
    *,
    aspect: FloatLike = 1.0,
    resample_s: int = 1,
    weighting: str | None = "blackman",
) -> Float[Array, "K R C 2"]:
    """Predictor (view px, (row, col)) of every view on the windows of ``grid``, from the slope
    m that maximises the sum over views of the correlation at m·(u_k, v_k) (module doc),
    each map divided by the window-overlap factor (``correlate.pair_overlap``, at least
    ``MIN_OVERLAP``): undivided, the Blackman overlap (0.2 at a quarter window on both axes)
    pulled the −20 mm slope 20 % short, 2.7 px at the outer views.

    uv: (K, 2) where the views look from, px (``bundle_uv``); aspect: lattice row spacing /
    pitch (t counted in rows: Δt = m·v / aspect rows); resample_s: view px per lenslet along s
    (Δs = m·u·resample_s px). The slopes searched put every view inside its map, in steps of at
    most half a px at the outermost view, refined by a parabola through the best three (m0).

    Then a fine stage: every view's windows offset by the whole px of m0·(u_k, v_k), the pixels
    whose match lies outside the view dropped from both windows, each view's own peak (Gaussian
    fit, within ``GATE`` px of m0's), and the least-squares slope through them. On undeformed
    windows the coarse m0 alone was short by 2.3 % at −20 mm (exact hexagonal camera, 0° plate;
    per window −5.8 … +0.2 %), the fine slope by 0.5 % (−2.2 … +0.05 %): RESULTS.md, "Hexagonal
    surfaces, third pass".
    """
    uv = jnp.asarray(uv, jnp.float32)
    coef = jnp.stack([uv[:, 1] / aspect, uv[:, 0] * resample_s], -1)  # px per unit slope
    h, w = grid.window
    reach = jnp.max(jnp.abs(coef), axis=0)  # (2,) px per unit slope at the outermost view
    half = jnp.asarray([h // 2 - 1, w // 2 - 1], jnp.float32)
    m_max = jnp.min(half / jnp.maximum(reach, 1e-6))
    n = 2 * max(h, w) + 1  # static; step ≤ (W/2) / (n/2) ≤ ½ px at the outermost view
    step = 2.0 * m_max / (n - 1)
    ref = jnp.asarray(reference, jnp.float32)
    views = jnp.asarray(views, jnp.float32)
    ref_w = extract_windows(ref, grid)
    overlap = jnp.maximum(jnp.asarray(pair_overlap(grid.window, weighting)), MIN_OVERLAP)
    overlap = overlap.reshape(1, 1, h, w)
    centre = jnp.asarray([h // 2, w // 2], jnp.float32)
    m = jnp.linspace(-1.0, 1.0, n) * m_max  # (n,)

    def coarse(score, xs):
        view, c = xs
        corr = correlate_windows(ref_w, extract_windows(view, grid), weighting=weighting)
        corr = corr / overlap  # the pull towards zero shift, large at these shifts
        return score + _sample(corr, centre[None, :] + m[:, None] * c[None, :]), None

    score, _ = lax.scan(coarse, jnp.zeros((*grid.counts, n), jnp.float32), (views, coef))
    m0 = _refined_max(score) * step - m_max  # (R, C)
    # Fine stage: each view's windows offset by the whole px of m0·c_k, so that its match sits
    # within ½ px (+ the error of m0) of the map centre, where neither the window edge nor the
    # weighting pulls it; pixels whose match lies outside the view are dropped from both
    # windows (as in the final pass: the 32-row windows of 40-row views cannot be offset by the
    # outer views' 7 rows otherwise). Each view's own peak there (Gaussian fit), gated to GATE
    # px of m0·c_k, and the least-squares slope through them.
    origins = jnp.asarray(grid.origins(), jnp.int32).reshape(*grid.counts, 2)
    pad = (h // 2, w // 2)  # ≥ the largest shift searched (m_max·reach)
    size = jnp.asarray(grid.shape, jnp.int32).reshape(1, 1, 1, 1, 2)
    iota = jnp.stack(jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij"), -1)[None, None]
    offset = jnp.asarray(pad, jnp.int32).reshape(1, 1, 2)
    unbias = jnp.asarray(pair_overlap(grid.window, weighting))

    def refine(sums, xs):
        view, c = xs
        c = c.reshape(1, 1, 2)
        pred = m0[..., None] * c  # (R, C, 2) px
        shift = jnp.round(pred).astype(jnp.int32)
        o = origins + shift
        padded = jnp.pad(view, ((pad[0], pad[0]), (pad[1], pad[1])), mode="edge")
        at = (o + offset).reshape(-1, 2)
        win = extract_at(padded, at, grid.window).reshape(*grid.counts, h, w)
        pix = o[..., None, None, :] + iota  # (R, C, h, w, 2) view px of the window's pixels
        inside = jnp.all((pix >= 0) & (pix < size), -1)
        corr = correlate_windows(
            fill_outside(ref_w, inside), fill_outside(win, inside), weighting=weighting
        )
        pk = find_peaks(corr, subpixel="gauss9", overlap=unbias)
        d = pk.shift + shift  # (R, C, 2) px
        ok = pk.valid & jnp.all(jnp.abs(d - pred) <= GATE, -1)
        dc = jnp.where(ok, jnp.sum(jnp.where(ok[..., None], d, 0.0) * c, -1), 0.0)
        return (sums[0] + dc, sums[1] + jnp.where(ok, jnp.sum(c * c), 0.0), sums[2] + ok), None

    zero = jnp.zeros(grid.counts, jnp.float32)
    (dc, cc, count), _ = lax.scan(refine, (zero, zero, zero), (views, coef))
    enough = count >= jnp.minimum(MIN_VIEWS, views.shape[0])
    best = jnp.where(enough, dc / jnp.where(enough, cc, 1.0), m0)
    return best[None, ..., None] * coef[:, None, None, :]


def fill_outside(win, inside):
    """Masked pixels of each window set to the mean of its inside pixels: after the
    correlation's own mean subtraction they are exactly 0, i.e. they drop out of the map."""
    axes = (-2, -1)
    n = jnp.sum(inside, axis=axes, keepdims=True)
    mean = jnp.sum(jnp.where(inside, win, 0.0), axis=axes, keepdims=True) / jnp.maximum(n, 1.0)
    return jnp.where(inside, win, mean)


def _refined_max(score):
    """Index (float) of the largest of ``score`` (..., n) along the last axis, refined by a
    parabola through the best three (an end point is moved one inwards)."""
    n = score.shape[-1]
    j = jnp.clip(jnp.argmax(score, axis=-1), 1, n - 2)
    sm, s0, sp = (jnp.take_along_axis(score, (j + d)[..., None], -1)[..., 0] for d in (-1, 0, 1))
    den = sm - 2.0 * s0 + sp
    frac = jnp.where(den < 0, 0.5 * (sm - sp) / jnp.where(den < 0, den, -1.0), 0.0)
    return j + jnp.clip(frac, -0.5, 0.5)
