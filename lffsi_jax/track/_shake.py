"""One frame of Shake-The-Box: the known particles (the predictions of established tracks) are
refined in the frame; new candidates are sought in the MART volume of the residual views (the
views less the refined known particles), so a real particle's light no longer seeds ghosts on
its lines of sight; then known and new are fitted together in one scene, where a candidate
whose light the known particles already explain fades below the support test."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from lffsi_jax._types import FloatLike, NumArray
from lffsi_jax.track._detect import detect_particles
from lffsi_jax.track._fit import refine_particles
from lffsi_jax.track._model import scene
from lffsi_jax.track._particles import ParticleFit
from lffsi_jax.track._settings import LocateSettings
from lffsi_jax.track._split import split_merged


def take(fit: ParticleFit, keep: NumArray) -> ParticleFit:
    """The rows ``keep`` (mask or indices) of a ``ParticleFit``, as NumPy arrays."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[keep], fit)


def join(a: ParticleFit, b: ParticleFit) -> ParticleFit:
    """The rows of ``a``, then those of ``b``."""
    return jax.tree_util.tree_map(lambda x, y: np.concatenate([x, y]), a, b)


def fresh(new: NumArray, known: NumArray, radius: FloatLike) -> np.ndarray:
    """Mask (N,) of the rows of ``new`` farther than ``radius`` mm from every ``known`` one."""
    if len(known) == 0 or len(new) == 0:
        return np.ones(len(new), bool)
    d, _ = cKDTree(known).query(new, k=1)
    return d > radius


def distinct(xyz: NumArray, moved: NumArray, radius: FloatLike) -> np.ndarray:
    """Mask (N,) of refined particles to keep: of two closer than ``radius`` mm (two predictions
    drawn onto one particle: fits that converge agree far better than a voxel) the one that
    moved less from its prediction."""
    keep = np.ones(len(xyz), bool)
    if len(xyz) > 1:
        pairs = cKDTree(xyz).query_pairs(radius, output_type="ndarray")
        i, j = pairs[:, 0], pairs[:, 1]
        keep[np.where(moved[i] > moved[j], i, j)] = False
    return keep


@eqx.filter_jit
def residual_views(views, uv, projector, fit: ParticleFit, settings: LocateSettings, resample):
    """``views (K, T, S)`` less the rendering of the particles of ``fit``."""
    q = jnp.concatenate(
        [fit.xyz, jnp.asarray(fit.intensity)[:, None], jnp.asarray(fit.sigma_px)[:, None]], 1
    )
    return views - scene(q, views, uv, projector, settings, resample)[1]


def unmerged(intensity: NumArray, ratio: FloatLike) -> np.ndarray:
    """Mask (N,) of the fits whose ``intensity`` stays within ``ratio`` × the median of all of
    them (all where ``ratio`` is 0): a brighter one is two overlapping particles fitted as
    one."""
    i = np.asarray(intensity, float)
    r = float(ratio)
    if r <= 0 or len(i) == 0:
        return np.ones(len(i), bool)
    return i <= r * np.median(i)


def _known(fit: ParticleFit, pred: NumArray, radius: NumArray, inside, sep: float) -> np.ndarray:
    """Mask of the refined predictions to keep: valid, within their search radius of the
    prediction, inside the volume, and one per particle (:func:`distinct`)."""
    xyz, ok = np.asarray(fit.xyz, float), np.array(fit.valid, bool)
    moved = np.linalg.norm(xyz - pred, axis=1)
    ok &= (moved <= radius) & inside(xyz)
    ok[ok] = distinct(xyz[ok], moved[ok], sep)
    return ok


def shake_frame(
    views: NumArray,
    uv: NumArray,
    projector,
    settings: LocateSettings,
    pred: NumArray,
    radius: NumArray,
    *,
    volume_of: Callable[[NumArray | None], NumArray | None],
    grid,
    inside: Callable[[NumArray], NumArray],
    same: float,
    sep: float,
    joint: bool = True,
    resample: int = 1,
) -> ParticleFit:
    """The particles of one frame (the kept rows: known first, then new).

    Args:
        views: the frame's views (K, n_t, n_s), background removed. uv: (K, 2) px.
        projector, settings, resample: as :func:`refine_particles`.
        pred, radius: (M, 3) mm predictions of the established tracks and their search radii
            (M,) mm (M may be 0).
        volume_of: residual views (or None: the frame's own) → MART volume on ``grid``, or
            None where nothing is left to reconstruct.
        inside: (N, 3) mm → (N,) bool, in the volume. same: a new particle this close (mm) to
            a known one is that one. sep: two known closer than this (mm) are one.
        joint: seek new candidates in the residual views and fit them with the known ones
            (Shake-The-Box); False: in the frame's own volume, fitted apart from the known.

    Fits brighter than ``settings.max_intensity_ratio`` × the frame's median are dropped
    (:func:`unmerged`), or with ``settings.split`` split into two particles where the views
    show two (``_split.split_merged``; the halves follow the other rows).
    """
    kept = _particles(
        views,
        uv,
        projector,
        settings,
        pred,
        radius,
        volume_of,
        grid,
        inside,
        same,
        sep,
        joint,
        resample,
    )
    keep = unmerged(kept.intensity, settings.max_intensity_ratio)
    if not settings.split or keep.all() or not keep.any():
        return take(kept, keep)
    ref = float(np.median(np.asarray(kept.intensity)[keep]))
    halves, _ = split_merged(
        views,
        uv,
        projector,
        kept,
        np.flatnonzero(~keep),
        settings,
        reference=ref,
        resample=resample,
    )
    return join(take(kept, keep), take(halves, inside(np.asarray(halves.xyz, float))))


def _particles(
    views,
    uv,
    projector,
    settings,
    pred,
    radius,
    volume_of,
    grid,
    inside,
    same,
    sep,
    joint,
    resample,
) -> ParticleFit:
    """:func:`shake_frame` before the merged-particle cull."""
    known = None
    if len(pred):
        fit = refine_particles(views, uv, projector, pred, settings, resample=resample)
        ok = _known(fit, pred, radius, inside, sep)
        if ok.any():
            known = take(fit, ok)
            pred, radius = pred[ok], radius[ok]
    if known is None or not joint:  # new particles from the frame's own volume, fitted alone
        vol = volume_of(None)
        cand = np.zeros((0, 3)) if vol is None else detect_particles(vol, grid, settings)
        found = refine_particles(
            views, uv, projector, np.asarray(cand, np.float32), settings, resample=resample
        )
        xn = np.asarray(found.xyz, float)
        ok = np.asarray(found.valid, bool) & inside(xn)
        if known is None:
            return take(found, ok)
        ok[ok] = fresh(xn[ok], np.asarray(known.xyz, float), same)
        return join(known, take(found, ok))
    res = residual_views(jnp.asarray(views), jnp.asarray(uv), projector, known, settings, resample)
    vol = volume_of(np.asarray(res))
    cand = np.zeros((0, 3)) if vol is None else detect_particles(vol, grid, settings)
    kx = np.asarray(known.xyz, np.float32)
    cand = np.asarray(cand, np.float32)
    cand = cand[fresh(cand, kx, same)]
    both = refine_particles(
        views, uv, projector, np.concatenate([kx, cand]), settings, resample=resample
    )
    m = len(kx)
    fk, fn = take(both, np.arange(m)), take(both, np.arange(m, len(both)))
    ok_k = _known(fk, pred, radius, inside, sep)
    xn = np.asarray(fn.xyz, float)
    ok_n = np.asarray(fn.valid, bool) & inside(xn)
    ok_n[ok_n] = fresh(xn[ok_n], np.asarray(fk.xyz, float)[ok_k], same)
    return join(take(fk, ok_k), take(fn, ok_n))
