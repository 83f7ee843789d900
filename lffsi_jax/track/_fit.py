"""Particle refinement by analysis-by-synthesis: each particle's 3D position (mm), intensity
and image σ (view px) are fitted by Levenberg–Marquardt (``optimistix``) to the measured
perspective views on a fixed patch per view, through any ``flow.Projector`` (the exact ray
model or a calibration's DLFC).

Overlaps are handled Shake-The-Box style: in each of ``settings.sweeps`` sweeps every
particle is fitted against the measured views minus the rendering of all *other* particles at
their current parameters, one colour group at a time (``_colour.py``: particles of a group
cannot overlap in any view and are fitted at once, vmapped; brightest first), which makes the
sweeps a block coordinate descent on the joint misfit: duplicates and overlapping neighbours
cannot oscillate, and a candidate whose light is taken by a brighter one fades and is culled.
With ``settings.search_samples`` > 0 the first sweep starts each fit from a depth search along
the particle's centre-view line of sight (``_search.py``). With ``settings.cluster`` > 1 the
later sweeps fit clusters of overlapping particles jointly (``_cluster.py``, ``_joint.py``),
the others alone.
The fit works in scaled parameters (one
unit = one view pixel of image motion, per axis; intensity and σ in units of their start), so
the damping treats every parameter alike. The covariance of the position comes
from the Jacobian and the residual at the solution (:func:`covariance`: by default
cluster-robust over the views, so it holds model mismatch, not only pixel noise), in mm², times
the fit's reduced χ² where it exceeds 1 (``chi2_scale``: its patch residual against the frame's
robust pixel noise, ``noise_level`` of the views less all fitted particles), which holds the
light of neighbours the scene lacks.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax import lax
from jaxtyping import ArrayLike, Float

from lffsi_jax.track._cluster import clusters
from lffsi_jax.track._colour import colour_groups
from lffsi_jax.track._covariance import chi2_scale, covariance, noise_level
from lffsi_jax.track._joint import cluster_covariance, fit_clusters
from lffsi_jax.track._model import (
    gaussian,
    inside,
    patch_pixels,
    peak,
    project_views,
    sample,
    scene,
)
from lffsi_jax.track._neighbours import (
    REACH,
    depth_range,
    neighbour_covariance,
    neighbour_grid,
    patch_images,
)
from lffsi_jax.track._particles import ParticleFit, checked, duplicates, rows
from lffsi_jax.track._search import depth_search, own_image
from lffsi_jax.track._settings import LocateSettings

_RTOL = _ATOL = 1e-5  # LM stops when a step moves < 1e-5 px (scaled units) and f stalls


def _scales(projector, uv, xyz, resample, i_ref, s_ref):
    """Parameter scales ``(5,)``: mm of motion per view pixel of image motion along x, y, z
    (RMS over the views), the reference intensity and σ."""
    jac = jax.jacfwd(lambda p: project_views(projector, uv, p, resample))(xyz)  # (K, 2, 3)
    mm = 1.0 / jnp.maximum(jnp.sqrt(jnp.mean(jnp.sum(jac**2, axis=1), axis=0)), 1e-6)
    return jnp.concatenate([mm, jnp.stack([i_ref, s_ref])])


def _residual_fn(projector, uv, resample, pix, mask, data, q, scale, area: bool):
    """Scaled parameters ``y (5,)`` (the physical ones ``q + y · scale``: x, y, z mm, intensity,
    σ px) → patch residual (model − data) / reference peak, ``(K·W²,)``."""
    ref = peak(scale[3], scale[4], area)

    def fn(y, _):
        p = q + y * scale
        st = project_views(projector, uv, p[:3], resample)
        model = gaussian(pix, st[:, None, :], p[3], p[4], area)
        return ((model - data) * mask).ravel() / ref

    return fn


def _patches(views, total, st, inten, sig, radius, area: bool):
    """Pixels, in-view mask and data (measured minus the other particles) of one particle."""
    pix = patch_pixels(st, radius)
    mask = inside(pix, views.shape[1:])
    own = gaussian(pix, st[:, None, :], inten, sig, area) * mask
    return pix, mask, sample(views, pix) - sample(total, pix) + own


def _all_st(projector, uv, xyz, resample):
    return jax.vmap(lambda p: project_views(projector, uv, p, resample))(xyz)


def _fit_group(q, idx, views, uv, projector, scales, settings, resample, dup, search=None):
    """Fit the particles ``idx (G,)`` (``N``: padding) of one colour against the views minus
    all the other particles ``q (N, 5)``; ``search``: the centre view's index to start each fit
    from the depth search along its line of sight there (``_search.py``), or None. A fit moves a
    particle's image by at most one view pixel per axis from its start (a trust region against
    runaway fits of ghosts); the intensity stays ≥ 0 and σ within ``SIGMA_RANGE`` ×
    ``settings.sigma_px``; duplicates ``dup`` stay as they are."""
    st, total = scene(q, views, uv, projector, settings, resample)
    solver = optx.LevenbergMarquardt(rtol=_RTOL, atol=_ATOL)
    lo, hi = settings.sigma_bounds()
    safe = jnp.minimum(idx, q.shape[0] - 1)

    def one(q_p, st_p, scale, skip):
        if search is None:
            pix, mask, data = _patches(
                views, total, st_p, q_p[3], q_p[4], settings.radius, settings.pixel_area
            )
            start = q_p
        else:  # the patch around the searched start, the particle's current image put back
            start = depth_search(projector, uv, search, q_p, views - total, settings, resample)
            pix = patch_pixels(project_views(projector, uv, start[:3], resample), settings.radius)
            mask = inside(pix, views.shape[1:])
            data = sample(views - total, pix) + own_image(pix, st_p, q_p, settings) * mask
        fn = _residual_fn(
            projector, uv, resample, pix, mask, data, start, scale, settings.pixel_area
        )
        y0 = jnp.zeros(5, jnp.float32)
        y = optx.least_squares(fn, solver, y0, max_steps=settings.iterations, throw=False).value
        new = start + jnp.concatenate([jnp.clip(y[:3], -1.0, 1.0), y[3:]]) * scale
        new = jnp.concatenate([new[:3], jnp.maximum(new[3:4], 0.0), jnp.clip(new[4:], lo, hi)])
        return jnp.where(skip, q_p, new)

    new = jax.vmap(one)(q[safe], st[safe], scales[safe], dup[safe])
    return q.at[idx].set(new, mode="drop")


def _finish(
    q, views, uv, projector, scales, settings: LocateSettings, resample, dup, many, cull=True
):
    """Covariance, residual and support of the particles at their final parameters (the members
    of the clusters ``many (C, G, M)``, or None: their block of the joint covariance);
    duplicates (``dup``, and with ``cull`` those that converged onto a brighter particle) are
    invalid."""
    st, total = scene(q, views, uv, projector, settings, resample)
    if cull:
        dup = dup | duplicates(st, q[:, 3])
    vmax = jnp.max(views, axis=(1, 2))
    need = settings.views_needed(views.shape[0])
    lo, hi = settings.sigma_bounds()
    noise = noise_level(views - total)
    area = settings.pixel_area

    def one(q_p, st_p, scale):
        pix, mask, data = _patches(
            views, total, st_p, q_p[3], q_p[4], settings.radius, settings.pixel_area
        )
        fn = _residual_fn(projector, uv, resample, pix, mask, data, q_p, scale, settings.pixel_area)
        y = jnp.zeros(5, jnp.float32)
        r = fn(y, None)
        jac = jax.jacfwd(fn)(y, None)  # (m, 5), scaled units
        m = jnp.sum(mask)
        ref = peak(scale[3], scale[4], settings.pixel_area)
        if settings.covariance == "neighbours":  # unmodelled particles around it
            lim = depth_range(q[:, 2], q[:, 3], q_p[2], scale[2])
            xi = neighbour_grid(q_p[:3], scale[:2], lim, settings.radius + REACH)
            img = patch_images(projector, uv, resample, pix, mask, q_p[4], ref, area)
            cov = neighbour_covariance(jac, r, m, xi, img, noise / ref)[:3, :3]
        else:
            cov = covariance(jac, r, mask, settings.covariance)[:3, :3]
        cov = cov * scale[:3, None] * scale[None, :3]
        cov = cov * chi2_scale(jnp.sum(r**2) * ref**2, m - 5.0, noise, settings.covariance)
        top = peak(q_p[3], q_p[4], settings.pixel_area)
        own = data[:, data.shape[1] // 2]  # at the projection, the other particles removed
        ok = (mask[:, mask.shape[1] // 2] > 0) & (own >= settings.support * top)
        ok = ok & (own >= settings.min_light * vmax)
        support = jnp.sum(ok.astype(jnp.int32))
        rms = jnp.sqrt(jnp.sum(r**2) / jnp.maximum(m, 1.0)) * ref
        bright = top >= settings.min_light * jnp.max(vmax)
        # σ not stuck at a bound (area model: at the lower one the image is one lenslet's box,
        # an in-focus particle, not a failed fit)
        free = ((q_p[4] > lo * 1.001) | settings.pixel_area) & (q_p[4] < hi * 0.999)
        valid = (support >= need) & bright & free & jnp.all(jnp.isfinite(q_p))
        return cov, rms, support, valid

    cov, rms, support, valid = jax.vmap(one)(q, st, scales)
    if many is not None:
        cov = cluster_covariance(
            q, cov, many, views, uv, projector, scales, settings, resample, dup, noise
        )
    diag = jnp.diagonal(cov, axis1=-2, axis2=-1)
    valid = valid & jnp.all(jnp.isfinite(cov), axis=(1, 2)) & jnp.all(diag > 0, axis=1)
    return ParticleFit(q[:, :3], q[:, 3], q[:, 4], cov, rms, support, valid & ~dup)


@eqx.filter_jit
def _start(views, uv, projector, xyz0, intensity0, settings: LocateSettings, resample: int):
    """Projections ``(N, K, 2)`` of the starting positions and the reference intensities: the
    given ones, or the median over the views of the light at the projection × 2πσ²."""
    st = _all_st(projector, uv, xyz0, resample)
    area = 1.0 / peak(1.0, settings.sigma_px, settings.pixel_area)  # intensity / peak value
    if intensity0 is None:
        centre = jnp.round(st).astype(jnp.int32)[:, :, None, :]
        light = jax.vmap(lambda c: sample(views, c)[:, 0])(centre)  # (N, K)
        intensity0 = jnp.median(light, axis=1) * area
    return st, jnp.maximum(intensity0, 1e-2 * jnp.max(views) * area)


@eqx.filter_jit
def _refine(
    views, uv, projector, xyz0, i_ref, groups, n_colours, settings, resample, centre, joint=None
):
    """``settings.sweeps`` sweeps over the ``n_colours`` colour groups ``(C, G)`` (the first
    from the depth search, when ``settings.search_samples`` > 0: ``centre`` is the centre
    view's index), then the covariance, support and culling. ``joint``: None, or (singles
    ``(C1, G1)``, their count, clusters ``(C2, G2, M)``, their count): every sweep after the
    search fits the singles one by one and the clusters jointly (``_joint.py``)."""
    scales = jax.vmap(lambda p, i: _scales(projector, uv, p, resample, i, settings.sigma_px))(
        xyz0, i_ref
    )
    dup = duplicates(_all_st(projector, uv, xyz0, resample), i_ref)
    sig0 = jnp.broadcast_to(settings.sigma_px, i_ref.shape)
    q = jnp.concatenate([xyz0, jnp.where(dup, 0.0, i_ref)[:, None], sig0[:, None]], axis=1)

    def singles(q, idx, count, search=None):
        return lax.fori_loop(
            0,
            count,
            lambda c, q: _fit_group(
                q, idx[c], views, uv, projector, scales, settings, resample, dup, search
            ),
            q,
        )

    def sweep(_, q, search=None):
        if joint is None or search is not None:
            return singles(q, groups, n_colours, search)
        one, n_one, many, n_many = joint
        q = singles(q, one, n_one)
        return lax.fori_loop(
            0,
            n_many,
            lambda c, q: fit_clusters(
                q, many[c], views, uv, projector, scales, settings, resample, dup
            ),
            q,
        )

    first = 0
    if settings.search_samples > 0:
        q, first = sweep(0, q, centre), 1
    q = lax.fori_loop(first, settings.sweeps, sweep, q)
    many = None if joint is None else joint[2]
    return _finish(q, views, uv, projector, scales, settings, resample, dup, many)


def refine_particles(
    views: Float[ArrayLike, "..."],  # (K, T, S); shapes validated below, with messages
    uv: Float[ArrayLike, "_K 2"],
    projector,
    xyz0: Float[ArrayLike, "_N _3"],
    settings: LocateSettings,
    *,
    intensity0: Float[ArrayLike, " _N"] | None = None,
    resample: int = 1,
) -> ParticleFit:
    """Fit every particle's position (mm), intensity and image σ to the measured views.

    Args:
        views: measured perspective views ``(K, n_t, n_s)`` (background removed).
        uv: ``(K, 2)`` perspectives of the views, px from the microimage centre.
        projector: any ``flow.Projector`` ``(xyz (n, 3) mm, uv (2,)) -> (s, t) (n, 2)``.
        xyz0: ``(N, 3)`` starting positions, mm (e.g. :func:`detect_particles`).
        settings: :class:`LocateSettings` (σ start, patch radius, steps, sweeps, culling).
        intensity0: ``(N,)`` starting intensities; None: from the light at the projections.
        resample: view samples per lenslet along s (2 for resampled hexagonal views).

    Raises ValueError naming the argument for mismatched shapes or NaN / inf inputs.
    """
    v = checked("views", views, "(K, n_t, n_s)", lambda a: a.ndim == 3)
    k = v.shape[0]
    uv = checked("uv", uv, f"(K, 2) with K = {k} views", lambda a: a.shape == (k, 2))
    xyz0 = checked("xyz0", xyz0, "(N, 3) mm", lambda a: a.ndim == 2 and a.shape[1] == 3)
    n = xyz0.shape[0]
    if intensity0 is not None:
        intensity0 = checked("intensity0", intensity0, f"({n},)", lambda a: a.shape == (n,))
    if not isinstance(settings, LocateSettings):
        raise ValueError(
            f"refine_particles: settings must be a LocateSettings, got {type(settings).__name__}"
        )
    if int(resample) != resample or resample < 1:
        raise ValueError(f"refine_particles: resample must be an integer ≥ 1, got {resample}")
    if n == 0:
        z = np.zeros((0,), np.float32)
        return ParticleFit(
            np.zeros((0, 3), np.float32),
            z,
            z,
            np.zeros((0, 3, 3), np.float32),
            z,
            np.zeros((0,), np.int32),
            np.zeros((0,), bool),
        )
    v, uv, xyz0 = jnp.asarray(v), jnp.asarray(uv), jnp.asarray(xyz0)
    i0 = None if intensity0 is None else jnp.asarray(intensity0)
    st, i_ref = _start(v, uv, projector, xyz0, i0, settings, int(resample))
    order = np.argsort(-np.asarray(i_ref), kind="stable")
    groups = colour_groups(np.asarray(st), order, 2 * settings.radius + 2)
    n_colours = rows(groups, n)
    centre = int(np.argmin(np.sum(np.asarray(uv) ** 2, axis=1)))  # the view nearest u = v = 0
    joint = None
    if settings.cluster > 1:
        r2 = 2 * settings.radius
        overlap = float(settings.cluster_px)
        one, many = clusters(np.asarray(st), order, overlap, r2 + 2, settings.cluster)
        joint = (jnp.asarray(one), rows(one, n), jnp.asarray(many), rows(many, n))
    groups = jnp.asarray(groups)
    r = int(resample)
    return _refine(v, uv, projector, xyz0, i_ref, groups, n_colours, settings, r, centre, joint)
