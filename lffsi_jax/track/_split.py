"""Splitting merged fits: a fit that carries the light of two overlapping particles (flagged by
its intensity, ``LocateSettings.max_intensity_ratio``) becomes two seeds, ± a half separation
around it along one of three directions (its centre-view line of sight, x, y); each pair is
fitted jointly (``_joint.fit_clusters``) against the views less every other particle, and the
direction whose pair leaves the least residual is kept. The split stands when the pair explains
the fit's patch better than the one particle by more than its five extra parameters justify
(an F-test of the residual sums at ``SPLIT_P``, the noise from the pair's own residual) and
both halves look like one particle (intensity within ``1 / ratio`` … ``ratio`` × the frame's
median, image σ inside its bounds, supported); else the fit is dropped, as before."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import ArrayLike, Float, Int
from scipy.stats import f as f_dist

from lffsi_jax._types import FloatLike, NumArray
from lffsi_jax.track._colour import _round_up
from lffsi_jax.track._fit import _finish, _scales
from lffsi_jax.track._joint import fit_clusters
from lffsi_jax.track._model import inside, patch_pixels, project_views, sample, scene
from lffsi_jax.track._particles import ParticleFit
from lffsi_jax.track._search import own_image
from lffsi_jax.track._settings import LocateSettings

SPLIT_P = 1e-3  # false-split rate of the F-test under pure pixel noise
EXTRA = 5  # parameters a second particle adds: x, y, z, intensity, σ
PASSES = 3  # joint fits of the pairs (each sees the other pairs' last state)
_PAD_ROWS, _PAD_PAIRS = 64, 16  # row counts rounded up to these (fewer recompilations)


def _directions(projector, uv, centre, xyz, resample):
    """``(3, 3)`` unit directions at ``xyz``: the centre view's line of sight, x, y."""
    jac = jax.jacfwd(lambda p: project_views(projector, uv[centre][None], p, resample)[0])(xyz)
    los = jnp.cross(jac[0], jac[1])
    los = los / jnp.maximum(jnp.linalg.norm(los), 1e-12)
    return jnp.stack([los, jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0])])


def _seeds(q_p, projector, uv, centre, sigma0, resample, axis):
    """Two seeds ``(2, 5)`` of one merged fit ``q_p (5,)``: ± a half separation along direction
    ``axis``, where the separation (view px, RMS over the views) widens one image of σ0 to the
    fitted σ (at least half of σ0), each with half the light and σ0."""
    d = _directions(projector, uv, centre, q_p[:3], resample)[axis]
    jac = jax.jacfwd(lambda p: project_views(projector, uv, p, resample))(q_p[:3])  # (K, 2, 3)
    px_per_mm = jnp.sqrt(jnp.mean(jnp.sum((jac @ d) ** 2, axis=1)))
    half = jnp.sqrt(jnp.maximum(q_p[4] ** 2 - sigma0**2, 0.25 * sigma0**2))
    step = d * half / jnp.maximum(px_per_mm, 1e-6)
    tail = jnp.stack([0.5 * q_p[3], sigma0])
    return jnp.stack([jnp.concatenate([q_p[:3] + s * step, tail]) for s in (1.0, -1.0)])


@eqx.filter_jit
def _fit_pairs(q, flagged, views, uv, projector, settings, resample, centre, sigma0, axis):
    """The scene ``q (N, 5)`` with each ``flagged (F,)`` fit (``N``: padding) replaced by a
    jointly fitted pair seeded along ``axis``: all parameters ``(N + 2F, 5)``, the pairs' rows
    ``(F, 2)`` and the residual sums of the one particle and of the pair on its patch, with
    the patch's pixel count ``(F,)``."""
    n, nf = q.shape[0], flagged.shape[0]
    live = flagged < n
    merged = q[jnp.minimum(flagged, n - 1)]  # (F, 5)
    seeds = jax.vmap(lambda p: _seeds(p, projector, uv, centre, sigma0, resample, axis))(merged)
    seeds = seeds.at[:, :, 3].multiply(live[:, None])  # padding: no light
    base = q.at[flagged, 3].set(0.0, mode="drop")  # the merged fits leave the scene
    q_all = jnp.concatenate([base, seeds[:, 0], seeds[:, 1]])
    rows = jnp.stack([n + jnp.arange(nf), n + nf + jnp.arange(nf)], 1)
    pairs = jnp.where(live[:, None], rows, q_all.shape[0])
    scales = jax.vmap(lambda p: _scales(projector, uv, p[:3], resample, p[3], p[4]))(
        jnp.where(q_all[:, 3:4] > 0, q_all, q_all.at[:, 3].set(1.0))
    )
    frozen = jnp.zeros(q_all.shape[0], bool)

    def one_pass(_, qa):
        return fit_clusters(qa, pairs, views, uv, projector, scales, settings, resample, frozen)

    q_all = lax.fori_loop(0, PASSES, one_pass, q_all)
    st_all, total = scene(q_all, views, uv, projector, settings, resample)
    rest = views - total

    def costs(p_single, pair):
        st_p = project_views(projector, uv, p_single[:3], resample)
        pix = patch_pixels(st_p, settings.radius)
        mask = inside(pix, views.shape[1:])
        safe = jnp.minimum(pair, q_all.shape[0] - 1)
        own = sum(own_image(pix, st_all[safe[m]], q_all[safe[m]], settings) for m in range(2))
        data = sample(rest, pix) + own
        single = own_image(pix, st_p, p_single, settings)
        rss1 = jnp.sum(((single - data) * mask) ** 2)
        rss2 = jnp.sum(((own - data) * mask) ** 2)
        return rss1, rss2, jnp.sum(mask)

    rss1, rss2, m = jax.vmap(costs)(merged, pairs)
    return q_all, pairs, rss1, rss2, m, scales


@eqx.filter_jit
def _finish_pairs(q_all, pairs, views, uv, projector, scales, settings, resample):
    """``_fit._finish`` of the scene with its pairs (their joint covariance), no duplicate cull
    (the F-test has decided whether the views tell the two halves apart)."""
    dup = jnp.zeros(q_all.shape[0], bool)
    return _finish(
        q_all, views, uv, projector, scales, settings, resample, dup, pairs[None], cull=False
    )


def split_merged(
    views: Float[ArrayLike, "K T S"],
    uv: Float[ArrayLike, "K 2"],
    projector,
    fit: ParticleFit,
    flagged: Int[ArrayLike, " F"],
    settings: LocateSettings,
    *,
    reference: FloatLike,
    resample: int = 1,
) -> tuple[ParticleFit, np.ndarray]:
    """Split the merged fits ``flagged`` (row indices into ``fit``, the frame's particles).

    Args:
        views: the frame's views (K, n_t, n_s), background removed. uv: (K, 2) px.
        projector, settings, resample: as :func:`~lffsi_jax.track.refine_particles`.
        fit: the frame's fitted particles (all rows enter the scene).
        flagged: (F,) rows of ``fit`` to split.
        reference: one particle's intensity (e.g. the median of the unflagged fits); each half
            must lie within ``1 / ratio`` … ``ratio`` × it (``ratio``:
            ``settings.max_intensity_ratio``, at least 1.5).

    Returns the halves of the accepted splits (a ``ParticleFit`` of 2 × S rows, the pairs
    one after the other) and the (F,) mask of the flagged fits that were split.
    """
    flagged = np.asarray(flagged, np.int64)
    nf = len(flagged)
    if nf == 0:
        return _empty(), np.zeros(0, bool)
    n = len(fit)
    n_pad, f_pad = _round_up(n, _PAD_ROWS), _round_up(nf, _PAD_PAIRS)
    q = np.zeros((n_pad, 5), np.float32)
    q[:, :3] = np.asarray(fit.xyz)[0]
    q[:, 4] = float(settings.sigma_px)
    q[:n, :3] = np.asarray(fit.xyz)
    q[:n, 3], q[:n, 4] = np.asarray(fit.intensity), np.asarray(fit.sigma_px)
    idx = np.full(f_pad, n_pad, np.int32)
    idx[:nf] = flagged
    uv = np.asarray(uv, np.float32)
    centre = int(np.argmin(np.sum(uv**2, axis=1)))
    unflagged = np.setdiff1d(np.arange(n), flagged)
    sigma0 = float(np.median(q[unflagged, 4])) if len(unflagged) else float(settings.sigma_px)
    args = (jnp.asarray(q), jnp.asarray(idx), jnp.asarray(views), jnp.asarray(uv), projector)
    best = None
    for axis in range(3):
        out = _fit_pairs(
            *args, settings, int(resample), centre, jnp.float32(sigma0), jnp.int32(axis)
        )
        out = [np.array(a) for a in out]
        if best is None:
            best = out
            continue
        better = out[3] < best[3]  # the pair's residual sum on the patch
        rows = out[1][better].ravel()
        rows = rows[rows < len(best[0])]
        best[0][rows], best[5][rows] = out[0][rows], out[5][rows]
        for k in (2, 3, 4):
            best[k][better] = out[k][better]
    q_all, pairs, rss1, rss2, m, scales = best
    res = _finish_pairs(
        *(jnp.asarray(a) for a in (q_all, pairs, views, uv)),
        projector,
        jnp.asarray(scales),
        settings,
        int(resample),
    )
    split = accepted(rss1[:nf], rss2[:nf], m[:nf])
    halves = jax.tree_util.tree_map(lambda a: np.asarray(a)[pairs[:nf].ravel()], res)
    ratio = max(float(settings.max_intensity_ratio), 1.5)
    inten = np.asarray(halves.intensity).reshape(nf, 2)
    ref = float(reference)
    single = (inten >= ref / ratio) & (inten <= ref * ratio)
    single &= np.asarray(halves.valid).reshape(nf, 2)
    split &= single.all(axis=1)
    keep = np.repeat(split, 2)
    return jax.tree_util.tree_map(lambda a: a[keep], halves), split


def accepted(rss1: NumArray, rss2: NumArray, m: NumArray, p: float = SPLIT_P) -> np.ndarray:
    """F-test per fit: the pair's residual sum ``rss2`` beats the one particle's ``rss1`` on
    ``m`` pixels by more than ``EXTRA`` parameters justify at false-alarm rate ``p``."""
    rss1, rss2, m = (np.asarray(a, float) for a in (rss1, rss2, m))
    dof = np.maximum(m - 2 * EXTRA, 1.0)
    stat = (rss1 - rss2) / EXTRA / np.maximum(rss2 / dof, 1e-30)
    return stat > f_dist.isf(p, EXTRA, dof)


def _empty() -> ParticleFit:
    z = np.zeros(0, np.float32)
    cov = np.zeros((0, 3, 3), np.float32)
    return ParticleFit(np.zeros((0, 3), np.float32), z, z, cov, z, np.zeros(0, np.int32), z > 0)
