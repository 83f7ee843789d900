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
from lffsi_jax.correlate import WindowGrid, correlate_windows, extract_windows, pair_overlap

MIN_OVERLAP = 0.1  # the window-overlap factor divided out, at least (noise gain ≤ 10×)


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
    most half a px at the outermost view, refined by a parabola through the best three.
    """
    uv = jnp.asarray(uv, jnp.float32)
    coef = jnp.stack([uv[:, 1] / aspect, uv[:, 0] * resample_s], -1)  # px per unit slope
    h, w = grid.window
    reach = jnp.max(jnp.abs(coef), axis=0)  # (2,) px per unit slope at the outermost view
    half = jnp.asarray([h // 2 - 1, w // 2 - 1], jnp.float32)
    m_max = jnp.min(half / jnp.maximum(reach, 1e-6))
    n = 2 * max(h, w) + 1  # static; step ≤ (W/2) / (n/2) ≤ ½ px at the outermost view
    m = jnp.linspace(-1.0, 1.0, n) * m_max
    ref_w = extract_windows(jnp.asarray(reference, jnp.float32), grid)
    overlap = jnp.maximum(jnp.asarray(pair_overlap(grid.window, weighting)), MIN_OVERLAP)
    overlap = overlap.reshape(1, 1, h, w)
    centre = jnp.asarray([h // 2, w // 2], jnp.float32)

    def add(score, xs):
        view, c = xs
        corr = correlate_windows(ref_w, extract_windows(view, grid), weighting=weighting)
        corr = corr / overlap  # the pull towards zero shift, large at these shifts
        return score + _sample(corr, centre[None, :] + m[:, None] * c[None, :]), None

    score0 = jnp.zeros((*grid.counts, n), jnp.float32)
    score, _ = lax.scan(add, score0, (jnp.asarray(views, jnp.float32), coef))
    j = jnp.clip(jnp.argmax(score, axis=-1), 1, n - 2)
    sm, s0, sp = (jnp.take_along_axis(score, (j + d)[..., None], -1)[..., 0] for d in (-1, 0, 1))
    den = sm - 2.0 * s0 + sp
    frac = jnp.where(den < 0, 0.5 * (sm - sp) / jnp.where(den < 0, den, -1.0), 0.0)
    best = (j + jnp.clip(frac, -0.5, 0.5)) * (2.0 * m_max / (n - 1)) - m_max  # (R, C)
    return best[None, ..., None] * coef[:, None, None, :]
