"""Depth-robust track fits: each track's depth z(t) is fitted by one polynomial of degree
``order`` over all its frames by iteratively reweighted least squares (Huber, then Tukey's
biweight), every point weighted by its own 1σ where it has one and the residuals scaled by the
track's own robust scatter (1.4826 × the median |r / σ|, at least 1: a point is never an
outlier within its own 1σ). A fit of a particle at a wrong depth (a neighbour's light, a
merged pair) then gets a small or zero weight, and the local velocity fit
(``_velocity.local_fit(weight=)``) leaves it out. Vectorised over tracks (NumPy)."""

from __future__ import annotations

import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.track._velocity import poly_fit

HUBER_C = 1.345  # the first rounds (convex: the start of the biweight)
TUKEY_C = 4.685  # biweight cut, in robust σ (95 % efficiency under Gaussian noise)
HUBER_ROUNDS, TUKEY_ROUNDS = 3, 6


def _huber(u: np.ndarray) -> np.ndarray:
    return np.minimum(1.0, HUBER_C / np.maximum(np.abs(u), 1e-300))


def _tukey(u: np.ndarray) -> np.ndarray:
    return np.where(np.abs(u) < TUKEY_C, (1.0 - (u / TUKEY_C) ** 2) ** 2, 0.0)


def depth_fit(
    position: NumArray, sigma: NumArray | None, order: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust whole-track polynomials of the depth.

    Args:
        position: (n_tracks, n_frames, 3) mm, NaN where absent.
        sigma: optional (n_tracks, n_frames, 3) 1σ of the positions, mm (its z column is
            used; NaN or None: 1 mm for all points, and the scale has no floor).
        order: polynomial degree; tracks of fewer than ``order + 3`` points (no redundancy
            to judge a point by) keep weight 1.

    Returns:
        weight (n_tracks, n_frames) in [0, 1] (0 where absent), the fitted depth
        (n_tracks, n_frames) mm at every frame (NaN where the track has fewer than
        ``order + 1`` points) and the standardised residual ``(z − fit) / (σ s)``
        (n_tracks, n_frames) (NaN where absent), s the track's robust scale.
    """
    pos = np.asarray(position, float)
    n, f = pos.shape[:2]
    mask = np.all(np.isfinite(pos), axis=-1)
    count = mask.sum(1)
    known = sigma is not None
    sig = np.asarray(sigma, float)[..., 2] if known else np.ones((n, f))
    known = known & np.isfinite(sig) & (sig > 0)
    sig = np.where(known, sig, 1.0)
    floor = np.where(known.any(1), 1.0, 1e-12)[:, None]  # in units of σ
    z = np.where(mask, pos[..., 2], 0.0)[..., None]
    tau = np.arange(f, dtype=float) - 0.5 * (f - 1)
    a = tau[:, None] ** np.arange(order + 1)  # (f, order + 1)
    active = count >= order + 3
    deg = np.full(n, order)
    w = mask.astype(float)
    u = np.zeros((n, f))
    for r in range(HUBER_ROUNDS + TUKEY_ROUNDS):
        coef = poly_fit(tau, z, mask, deg, w / sig**2)[..., 0]  # (n, order + 1)
        res = np.where(mask, (z[..., 0] - coef @ a.T) / sig, np.nan)
        with np.errstate(all="ignore"):
            scale = np.maximum(1.4826 * np.nanmedian(np.abs(res), axis=1), floor[:, 0])
        u = res / scale[:, None]
        rho = _huber if r < HUBER_ROUNDS else _tukey
        w = np.where(active[:, None] & mask, rho(np.where(mask, u, 0.0)), mask.astype(float))
    coef = poly_fit(tau, z, mask, deg, w / sig**2)[..., 0]
    fitted = np.where((count >= order + 1)[:, None], coef @ a.T, np.nan)
    return np.where(mask, w, 0.0), fitted, np.where(mask, u, np.nan)


def depth_weights(position: NumArray, sigma: NumArray | None, order: int) -> np.ndarray:
    """The sample weights (n_tracks, n_frames) of :func:`depth_fit`, normalised by each
    track's largest (so a track whose points all keep weight 1 gets the plain fit)."""
    w = depth_fit(position, sigma, order)[0]
    top = w.max(axis=1, keepdims=True)
    return np.where(top > 0, w / np.where(top > 0, top, 1.0), 0.0)
