"""Disparities between the centre perspective and every other perspective (paper §4.1.1).

1. Multigrid window-deformation PIV of the reference view against all K other views in one
   batched call (``correlate.piv_stack``: normalised correlation, Blackman weighting, 2D
   Gaussian subpixel fit, median test between passes).
2. One final pass per view with the *reference held fixed* (only the other view is deformed by
   the predictor): the measured displacement is then that of the reference point at the window
   centre, so that the positions in all views form one bundle of the same object point (the
   symmetric passes attribute it to the midpoint, which differs from view to view). This pass
   also measures the peak-ratio SNR with an exclusion box matched to the speckle size
   (``snr_exclusion``; the 2-px box of the PIV passes lies on the flank of a 5–9 px speckle's
   correlation peak, which caps the ratio near 2).
3. Border masking in that pass: near the view border the match of a reference window lies
   partly outside the view (disparities reach ±5 lenslets at |uv| = 5 on 16-px windows); the
   deformation clamps those samples to the edge, and the repeated edge pixels bias the peak
   towards the predictor by a share that grows with the disparity, i.e. with |uv| — a
   per-window *scale* error of the bundle (Fig. 4 at +20 mm, all windows: per-window slope std
   0.0058 → 0.0044, the interior windows' level). Those pixels are removed from both windows.

Units: view pixels (array order row, col) inside, microlens units (s, t) outside.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float

from lffsi_jax.correlate import (
    correlate_windows,
    deform_pair,
    extract_windows,
    find_peaks,
    interp_matrix,
    pair_overlap,
    piv_stack,
    resample,
    window_grid,
)


class Disparities(NamedTuple):
    """Per window (n = number of windows, K views besides the reference).

    st: (n, 2) window centres in the reference view, continuous lenslet coords (s, t).
    disparity: (n, K, 2) (Δs, Δt) from the reference to each view, microlens units; NaN where
        the peak was invalid.
    snr: (n, K) peak ratio of the final pass (0 where invalid, inf where no second peak).
    strength: (n, K) normalised correlation peak height.
    valid: (n, K) the final peak was valid (interior, finite, positive).
    counts: the window grid shape (rows, cols), static.
    """

    st: Float[Array, "n 2"]
    disparity: Float[Array, "n K 2"]
    snr: Float[Array, "n K"]
    strength: Float[Array, "n K"]
    valid: Bool[Array, "n K"]
    counts: tuple


def _fill_outside(win, inside):
    """Masked pixels of each window set to the mean of its inside pixels: after the
    correlation's own mean subtraction they are exactly 0, i.e. they drop out of the map."""
    axes = (-2, -1)
    n = jnp.sum(inside, axis=axes, keepdims=True)
    mean = jnp.sum(jnp.where(inside, win, 0.0), axis=axes, keepdims=True) / jnp.maximum(n, 1.0)
    return jnp.where(inside, win, mean)


def _final_pass(ref, view, disp, grid, *, order, weighting, subpixel, exclusion, unbias, mask_outside,
                min_inside):
    """Deform ``view`` only, by the predictor ``disp`` (grid, px), and re-correlate.

    mask_outside: pixels whose deformed sample lies outside ``view`` (the border is clamped,
    so they repeat the edge) are removed from both windows of the pair (``_fill_outside``);
    windows with less than ``min_inside`` of their pixels inside are flagged invalid.
    """
    to_px = [interp_matrix(grid.centres(k), np.arange(grid.shape[k]), 3) for k in range(2)]
    d_px = resample(disp, to_px)
    a, b = deform_pair(ref, view, d_px, order=order, symmetric=False)
    wa, wb = extract_windows(a, grid), extract_windows(b, grid)
    inside_frac = jnp.ones(grid.counts, jnp.float32)
    if mask_outside:
        inside = jnp.ones(ref.shape, bool)
        for k in range(2):
            x = lax.broadcasted_iota(jnp.float32, ref.shape, k) + d_px[..., k]
            inside = inside & (x >= 0.0) & (x <= ref.shape[k] - 1.0)
        win_in = extract_windows(inside.astype(jnp.float32), grid) > 0.5
        wa, wb = _fill_outside(wa, win_in), _fill_outside(wb, win_in)
        inside_frac = jnp.mean(win_in, axis=(-2, -1))
    corr = correlate_windows(wa, wb, weighting=weighting)
    overlap = pair_overlap(grid.window, weighting) if unbias else None
    pk = find_peaks(corr, subpixel=subpixel, exclusion=exclusion, overlap=overlap)
    return disp + pk.shift, pk.snr, pk.strength, pk.valid & (inside_frac >= min_inside)


def measure_disparities(
    reference: Float[Array, "T S"],
    views: Float[Array, "K T S"],
    *,
    windows: tuple = (64, 32, 32),
    overlaps: tuple = (32, 16, 16),
    resample_s: int = 1,
    weighting: str | None = "blackman",
    subpixel: str = "gauss9",
    snr_exclusion: int = 4,
    order: int = 3,
    unbias: bool = True,
    final_passes: int = 1,
    mask_outside: bool = True,
    min_inside: float = 0.5,
    batch_size: int | None = None,
) -> Disparities:
    """Disparity of every window of ``reference`` in each of ``views`` (see module doc).

    Args:
        reference: centre perspective (u = v = 0), (T, S) view pixels.
        views: the other K perspectives, same shape.
        windows, overlaps: per-pass window sizes and overlaps, view px (paper: [64, 32, 32]
            and [32, 16, 16] on 942×628 views).
        resample_s: view samples per lenslet along s (``perspective_views(resample=)``).
        weighting, subpixel: correlation weighting and subpixel estimator (see ``correlate``).
        snr_exclusion: half-width (px) of the box around the main peak excluded when searching
            the second peak; about the speckle radius in view pixels.
        order: B-spline order of the final pass's deformation (1, 3 or 5).
        unbias: divide the window-overlap factor out of every peak fit (``correlate.piv``).
        final_passes: reference-fixed passes (each re-deforms by the previous result).
        mask_outside: in the final pass, drop from both windows the pixels whose match lies
            outside the view (see module doc, 3.); min_inside: the smallest share of a
            window's pixels that must remain, else its disparity is flagged invalid.
        batch_size: views processed at once (``lax.map``), to bound memory; None: all.
    """
    if views.ndim != 3 or views.shape[1:] != reference.shape:
        raise ValueError(f"views must be (K, *reference.shape) = (K, {reference.shape}), got {views.shape}")
    ref = reference.astype(jnp.float32)
    stack = views.astype(jnp.float32)
    if final_passes < 1:
        raise ValueError(f"final_passes must be >= 1, got {final_passes}")
    opts = dict(weighting=weighting, subpixel=subpixel, exclusion=snr_exclusion, unbias=unbias)
    pred = piv_stack(ref, stack, tuple(windows), tuple(overlaps), batch_size=batch_size, **opts)
    grid = window_grid(ref.shape, windows[-1], overlaps[-1])
    k = stack.shape[0]

    def final(xs):
        view, d = xs
        for _ in range(final_passes):
            d_new, snr, strength, valid = _final_pass(ref, view, d, grid, order=order, mask_outside=mask_outside,
                                                      min_inside=min_inside, **opts)
            d = jnp.where(valid[..., None], d_new, d)
        return d_new, snr, strength, valid

    disp, snr, strength, valid = lax.map(final, (stack, pred.displacement),
                                         batch_size=k if batch_size is None else batch_size)
    n = grid.n_windows
    pos = jnp.asarray(grid.positions().reshape(n, 2), jnp.float32)  # (row, col)
    st = jnp.stack([pos[:, 1] / resample_s, pos[:, 0]], -1)
    d = disp.reshape(k, n, 2)
    d = jnp.stack([d[..., 1] / resample_s, d[..., 0]], -1)  # (Δs, Δt)
    to_nk = lambda x: jnp.moveaxis(x.reshape(k, n, *x.shape[3:]), 0, 1)  # noqa: E731
    return Disparities(st, jnp.moveaxis(d, 0, 1), to_nk(snr), to_nk(strength), to_nk(valid), grid.counts)


def view_pixels(st: Float[Array, "... 2"], resample_s: int = 1) -> Float[Array, "... 2"]:
    """Continuous lenslet coords (s, t) → view pixel coords (row, col)."""
    return jnp.stack([st[..., 1], st[..., 0] * resample_s], -1)

