"""Temporal consistency of tracks (Shake-The-Box style): each track of at least
``order + 2`` points is fitted by one polynomial of degree ``order`` over all its frames; a
point whose standardised residual ``r / √(1 − h)`` (``h``: its leverage in the fit, so an end
point counts as much as a middle one) exceeds ``k`` × the per-frame scatter (per axis, pooled
robustly over all tracks: 1.4826 × MAD of the standardised residuals) is dropped, the worst
point of a track first, one per round. A dropped point inside a track leaves a gap
that the velocity fit bridges; one at an end shortens the track."""

from __future__ import annotations

import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.track._velocity import poly_fit

ROUNDS = 2  # rounds of dropping: at most this many points per track


def track_residuals(position: NumArray, order: int) -> np.ndarray:
    """Standardised residuals ``r / √(1 − h)`` ``(n_tracks, n_frames, 3)`` mm of each track's
    polynomial of degree ``order`` over all its frames (unit scatter × the noise under pure
    noise; NaN where absent or the track holds fewer than ``order + 2`` points)."""
    pos = np.asarray(position, float)
    n, f = pos.shape[:2]
    mask = np.all(np.isfinite(pos), axis=-1)
    count = mask.sum(1)
    tau = np.arange(f, dtype=float) - 0.5 * (f - 1)
    coef = poly_fit(tau, pos, mask, np.full(n, order))
    a = tau[:, None] ** np.arange(order + 1)  # (f, p)
    fitted = np.einsum("fk,nkc->nfc", a, coef)
    w = mask.astype(float)
    ata = np.einsum("fi,nf,fj->nij", a, w, a) + (count < order + 1)[:, None, None] * np.eye(
        order + 1
    )
    lev = np.einsum("fi,nij,fj->nf", a, np.linalg.inv(ata), a)  # leverage of each frame
    ok = mask & (count >= order + 2)[:, None]
    scale = np.sqrt(np.clip(1.0 - lev, 1e-6, None))
    return np.where(ok[..., None], (pos - fitted) / scale[..., None], np.nan)


def scatter(res: NumArray) -> np.ndarray:
    """Robust per-frame scatter ``(3,)`` mm per axis of standardised residuals ``(n, f, 3)``
    (NaN: none)."""
    flat = np.asarray(res).reshape(-1, 3)
    flat = flat[np.all(np.isfinite(flat), axis=1)]
    if len(flat) == 0:
        return np.full(3, np.nan)
    return 1.4826 * np.median(np.abs(flat - np.median(flat, axis=0)), axis=0)


def drop_outliers(position: NumArray, order: int, k: float) -> tuple[np.ndarray, int]:
    """``position (n_tracks, n_frames, 3)`` with the points beyond ``k`` × the scatter (see the
    module) set to NaN, and the number dropped; ``k`` ≤ 0: nothing dropped."""
    pos = np.array(position, float)
    if k <= 0 or pos.shape[0] == 0:
        return pos, 0
    res = track_residuals(pos, order)
    sigma = np.maximum(scatter(res), 1e-12)  # one scatter for all rounds
    dropped = 0
    for _ in range(ROUNDS):
        z = np.max(np.abs(res) / sigma, axis=-1)  # (n, f), NaN: no redundancy
        z = np.where(np.isfinite(z), z, 0.0)
        worst = np.argmax(z, axis=1)
        bad = z[np.arange(len(z)), worst] > k
        if not bad.any():
            break
        pos[np.flatnonzero(bad), worst[bad]] = np.nan
        dropped += int(bad.sum())
        res = track_residuals(pos, order)
    return pos, dropped


def track_chi2(position: NumArray, sigma: NumArray, order: int) -> np.ndarray:
    """Reduced χ² ``(n_tracks,)`` of each track's polynomial of degree ``order`` over all its
    frames against the points' own 1σ ``sigma (n_tracks, n_frames, 3)`` mm: the mean over its
    points and axes of ``(r / √(1 − h) / σ)²`` (expectation 1 when the errors are the stated
    ones); NaN where the track holds fewer than ``order + 2`` points."""
    z = track_residuals(position, order) / np.asarray(sigma, float)
    z2 = z.reshape(len(z), -1) ** 2
    ok = np.isfinite(z2)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok.any(1), np.where(ok, z2, 0.0).sum(1) / ok.sum(1), np.nan)


def quality(tracks) -> np.ndarray:
    """``track_chi2`` of ``tracks`` (a ``Tracks`` with ``sigma``) over its median across the
    tracks (so a common mis-scale of the fit's covariance cancels): ≈ 1 for a typical track,
    large for one that jumps (a swap, a ghost point); NaN without redundancy."""
    if tracks.sigma is None:
        raise ValueError(
            "the track-quality gate needs the tracks' position uncertainty (sigma): link "
            "them with sigmas= (link_tracks) or from reconstruct_tracks, or set max_chi2 = 0"
        )
    chi2 = track_chi2(tracks.position, tracks.sigma, tracks.order)
    fin = chi2[np.isfinite(chi2)]
    return chi2 / np.median(fin) if fin.size else chi2
