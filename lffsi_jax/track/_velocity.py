"""Local polynomial fits of tracks with gaps (NaN): smoothed position, velocity and
acceleration at any (fractional) frame, and the extrapolation that predicts a track's next
position. Vectorised over tracks (NumPy, batched normal equations); no loop over particles."""

from __future__ import annotations

import numpy as np

from lffsi_jax._types import NumArray


def poly_fit(
    tau: NumArray,
    pos: NumArray,
    mask: NumArray,
    degree: NumArray | int,
    weight: NumArray | None = None,
) -> np.ndarray:
    """(Weighted) least-squares polynomials ``p(τ) = Σ_k c_k τ^k`` of each track's window.

    Args:
        tau: (M, W) or (W,) frame offsets of the window samples from the evaluation point.
        pos: (M, W, 3) positions, mm (values where ``mask`` is False are ignored; any number
            of columns may stand in for the 3).
        mask: (M, W) bool, the samples present.
        degree: per-track degree (M,) (or one int), at most ``count - 1`` (not checked).
        weight: optional (M, W) sample weights ≥ 0 (None: all 1), shared by the columns.

    Returns:
        (M, D + 1, 3) coefficients c_k, one column per column of ``pos`` (D = max degree;
        c_k = 0 for k above a track's degree), so c_0 is the position, c_1 the velocity
        (mm/frame) and 2 c_2 the acceleration at τ = 0.
    """
    m, w = mask.shape
    deg = np.broadcast_to(np.asarray(degree, int), (m,))
    d1 = int(deg.max(initial=0)) + 1
    tau = np.broadcast_to(np.asarray(tau, float), (m, w))
    wt = mask.astype(float) if weight is None else np.where(mask, weight, 0.0)
    k = np.arange(d1)
    a = tau[..., None] ** k  # (M, W, D+1)
    used = k[None, :] <= deg[:, None]  # (M, D+1)
    a = np.where(used[:, None, :], a, 0.0)
    ata = np.einsum("mwi,mw,mwj->mij", a, wt, a)
    # unused powers: identity rows, so their coefficient solves to 0
    ata += np.einsum("mi,ij->mij", ~used, np.eye(d1))
    # too few samples for the degree: c = 0 rather than a singular system (callers flag these)
    ata += ((wt > 0).sum(-1) < deg + 1)[:, None, None] * np.eye(d1)
    atb = np.einsum("mwi,mw,mwc->mic", a, wt, np.where(mask[..., None], pos, 0.0))
    return np.linalg.solve(ata, atb)


def _windows(position: NumArray, centres: NumArray, half_window: int, order: int, weight=None):
    """The samples of each track's window around ``centres``: offsets ``tau (n·C, W)``, positions
    ``(n·C, W, 3)``, mask ``(n·C, W)`` (present with a weight > 0, in the window, and the window
    fit ``ok``), ``ok (n, C)``, per-window degree ``(n, C)`` (see :func:`local_fit`), the
    window's frames ``(C, W)`` and its sample weights ``(n·C, W)`` (``weight (n, f)``; None:
    1)."""
    n, f = position.shape[:2]
    c = len(centres)
    # the window's frames, gathered (C, W): floor(centre) - h … floor(centre) + h + 1
    frames = np.floor(centres)[:, None].astype(int) + np.arange(-half_window, half_window + 2)
    tau = frames - centres[:, None]
    inside = (frames >= 0) & (frames < f) & (np.abs(tau) <= half_window + 1e-9)
    cols = np.clip(frames, 0, f - 1)
    win = position[:, cols]  # (n, C, W, 3)
    present = np.all(np.isfinite(win), axis=-1) & inside[None]
    wt = np.ones(present.shape) if weight is None else np.asarray(weight, float)[:, cols]
    mask = present & (wt > 0)
    near = np.abs(tau) < 1.0 - 1e-9  # the frames next to the centre (itself if integral)
    here = np.all(present | ~near[None], axis=-1)
    count = mask.sum(-1)
    ok = here & (count >= 2)
    deg = np.clip(np.minimum(order, count - 1), 0, None)  # (n, C)
    w = frames.shape[1]
    tau = np.broadcast_to(tau[None], (n, c, w)).reshape(n * c, w)
    mask = (mask & ok[..., None]).reshape(n * c, w)
    wt = np.where(mask, wt.reshape(n * c, w), 0.0)
    return tau, win.reshape(n * c, w, 3), mask, ok, deg, frames, wt


def local_fit(
    position: NumArray,
    centres: NumArray,
    *,
    half_window: int = 2,
    order: int = 2,
    weight: NumArray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration of every track at the (fractional) frames
    ``centres`` from a polynomial of degree ``order`` fitted to the samples within
    ``|frame - centre| ≤ half_window``, lowered to ``samples - 1`` where the window holds fewer
    (a track bridged over a gap: a line through its two samples next to the centre).

    Args:
        position: (n_tracks, n_frames, 3) mm, NaN where absent.
        centres: (C,) frames (e.g. ``arange(n_frames)``, or ``arange(n_frames - 1) + 0.5`` for
            frame pairs).
        weight: optional (n_tracks, n_frames) sample weights ≥ 0 (e.g. a robust fit's,
            :func:`~lffsi_jax.track._robust.depth_weights`); a sample of weight 0 counts as
            absent from the fit (not from the presence test next to the centre). None: all 1.

    Returns:
        position (n_tracks, C, 3) mm, velocity mm/frame and acceleration mm/frame² (zero for
        ``order < 2``, NaN where the degree was lowered below 2); NaN where the window holds
        fewer than 2 samples or the track is absent at the frames next to the centre (no
        extrapolation).
    """
    position = np.asarray(position, float)
    n = position.shape[0]
    centres = np.asarray(centres, float)
    c = len(centres)
    tau, win, mask, ok, deg, _, wt = _windows(position, centres, half_window, order, weight)
    coef = poly_fit(tau, win, mask, deg.reshape(n * c), wt)
    coef = np.pad(coef, ((0, 0), (0, order + 1 - coef.shape[1]), (0, 0)))  # degrees lowered
    coef = coef.reshape(n, c, order + 1, 3)
    nan = np.where(ok[..., None], 1.0, np.nan)
    if order >= 2:
        acc = 2 * coef[:, :, 2] * np.where((deg >= 2)[..., None], 1.0, np.nan)
    else:
        acc = np.zeros_like(coef[:, :, 0])
    return coef[:, :, 0] * nan, coef[:, :, 1] * nan, acc * nan


def velocity_variance(
    position: NumArray,
    sigma: NumArray,
    centres: NumArray,
    *,
    half_window: int = 2,
    order: int = 2,
    weight: NumArray | None = None,
) -> np.ndarray:
    """Variance (n_tracks, C, 3) (mm/frame)² of :func:`local_fit`'s velocity, propagated from
    independent position errors of 1σ ``sigma`` (n_tracks, n_frames, 3) mm: the velocity is
    the linear map ``v = Σ_w L_w p_w`` of its window's samples (``L``: the second row of the
    least-squares solve, with the sample ``weight`` held fixed), so its variance is
    ``Σ_w L_w² σ_w²``; NaN where the fit is."""
    position = np.asarray(position, float)
    n = position.shape[0]
    centres = np.asarray(centres, float)
    c = len(centres)
    tau, _, mask, ok, deg, frames, wt = _windows(position, centres, half_window, order, weight)
    sig = np.asarray(sigma, float)[:, np.clip(frames, 0, position.shape[1] - 1)]
    sig = sig.reshape(n * c, -1, 3)
    m, w = mask.shape
    # L: the response of c_1 to a unit sample in each window slot (poly_fit is linear, and
    # solves for any number of columns at once)
    unit = np.broadcast_to(np.eye(w), (m, w, w))
    lmap = poly_fit(tau, unit, mask, deg.reshape(m), wt)  # (m, D + 1, w)
    lw = np.where(mask, lmap[:, 1, :], 0.0) if lmap.shape[1] > 1 else np.zeros((m, w))
    var = np.einsum("mw,mwc->mc", lw**2, np.where(mask[..., None], sig**2, 0.0))
    return np.where(ok[..., None], var.reshape(n, c, 3), np.nan)


def extrapolate(window: NumArray, ahead: NumArray, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Predict each track ``ahead`` frames after the last sample of its window.

    Args:
        window: (M, W, 3) the last W frames of each track, mm, NaN where absent.
        ahead: (M,) frames from the window's last frame to the predicted frame (≥ 1).
        order: the polynomial degree, lowered per track to ``samples - 1``.

    Returns:
        (M, 3) predicted positions mm, and (M,) the samples behind each prediction.
    """
    w = window.shape[1]
    mask = np.all(np.isfinite(window), axis=-1)
    count = mask.sum(-1)
    tau = (np.arange(w) - (w - 1))[None, :] - np.asarray(ahead, float)[:, None]
    deg = np.clip(np.minimum(order, count - 1), 0, None)
    coef = poly_fit(tau, window, mask, deg)
    return coef[:, 0], count
