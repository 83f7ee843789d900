"""Per-bin statistics of track-point velocities (``bin_tracks``): the (inverse-variance)
weighted mean with its propagated 1σ, and the weighted median, vectorised over bins and axes
(NumPy: the number of points per bin varies)."""

from __future__ import annotations

import numpy as np

from lffsi_jax._types import NumArray

STATISTICS = ("mean", "median", "linear")
WEIGHTS = ("equal", "inverse_variance")


def weighted_mean(flat: NumArray, vel: NumArray, w: NumArray, size: int):
    """Mean ``(size, 3)`` of ``vel (n, 3)`` per bin ``flat (n,)`` with weights ``w (n, 3)``, and
    its 1σ ``(size, 3)`` from the points' variances ``1 / w`` (NaN where empty; with equal
    weights the caller passes the variances separately)."""
    sw = np.stack([np.bincount(flat, w[:, c], minlength=size) for c in range(3)], -1)
    s = np.stack([np.bincount(flat, w[:, c] * vel[:, c], minlength=size) for c in range(3)], -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(sw > 0, s / sw, np.nan), np.where(sw > 0, 1.0 / np.sqrt(sw), np.nan)


def mean_sigma(flat: NumArray, var: NumArray, size: int) -> np.ndarray:
    """1σ ``(size, 3)`` of the plain mean of each bin's points of variances ``var (n, 3)``."""
    n = np.bincount(flat, minlength=size)[:, None]
    sv = np.stack([np.bincount(flat, var[:, c], minlength=size) for c in range(3)], -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt(sv) / n, np.nan)


def weighted_median(flat: NumArray, vel: NumArray, w: NumArray, size: int) -> np.ndarray:
    """Weighted median ``(size, 3)`` of ``vel (n, 3)`` per bin ``flat (n,)``, weights ``w
    (n, 3)``: the value where the cumulative weight of the sorted points reaches half the
    bin's; where it lands exactly on half, the mean of that point and the next (equal weights:
    ``numpy.median``). NaN where empty."""
    out = np.full((size, 3), np.nan)
    if len(flat) == 0:
        return out
    for c in range(3):
        o = np.lexsort((vel[:, c], flat))
        f, v, wt = flat[o], vel[o, c], w[o, c]
        start = np.searchsorted(f, f, side="left")  # first point of each point's bin
        cum = np.cumsum(wt)
        before = np.concatenate([[0.0], cum])[start]
        within = cum - before  # cumulative weight inside the bin, this point included
        half = 0.5 * np.bincount(f, wt, minlength=size)[f]
        tol = 1e-9 * np.maximum(half, 1e-300)
        reached = within >= half - tol
        first = np.ones(len(f), bool)
        first[1:] = f[1:] != f[:-1]
        prev_reached = np.concatenate([[False], reached[:-1]]) & ~first
        pick = reached & ~prev_reached  # the first point of its bin at or past half
        idx = np.flatnonzero(pick)
        val = v[idx]
        exact = np.abs(within[idx] - half[idx]) <= tol[idx]
        nxt = np.minimum(idx + 1, len(f) - 1)
        same_bin = f[nxt] == f[idx]
        val = np.where(exact & same_bin, 0.5 * (val + v[nxt]), val)
        out[f[idx], c] = val
    return out
