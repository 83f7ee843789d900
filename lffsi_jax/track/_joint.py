"""Joint fit of clusters of overlapping particles (``_cluster.py``): the positions,
intensities and image σ of all members of a cluster (at most ``M``, padded and masked: static
shapes) are fitted together by one Levenberg–Marquardt on the union of their patches (a pixel
two patches share counted once), against the views less every particle outside the cluster,
with the model the sum of the members' images. Where the one-by-one sweeps converge at ≈ 0.8×
per sweep on two overlapping particles (each fit sees the other's current error as data), the
joint fit resolves their shared light in one step. Vmapped over the clusters of a colour group,
inside the jitted refinement (``_fit.py``); the same scaled parameters, step limit and bounds
as the single fit. The covariance of a member is its block of the cluster's joint covariance:
the marginal one, which holds the trade of light between overlapping neighbours that a
particle's own fit (the others held fixed) cannot see."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import ArrayLike, Bool, Float, Int

from lffsi_jax.track._covariance import chi2_scale, covariance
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
from lffsi_jax.track._search import own_image

_RTOL = _ATOL = 1e-5  # as the single fit (``_fit.py``)


def _union_mask(pix, st, live, radius: int, view_shape):
    """``(M, K, W2)`` 1 where a member's patch pixel lies in the view and in no earlier live
    member's patch (the union of the patches, each pixel once), 0 for padding."""
    box = jnp.round(st).astype(jnp.int32)  # (M, K, 2) patch centres
    m = st.shape[0]
    # (M, M', K, W2): pixel of member a inside the patch of member b
    within = jnp.all(jnp.abs(pix[:, None] - box[None, :, :, None, :]) <= radius, axis=-1)
    earlier = (jnp.arange(m)[None, :] < jnp.arange(m)[:, None]) & live[None, :]
    seen = jnp.any(within & earlier[:, :, None, None], axis=1)
    return inside(pix, view_shape) * (~seen & live[:, None, None])


def _problem(q, members, views, total, st_all, uv, projector, scales, frozen, settings, resample):
    """The scaled residual ``fn (y (M, 5)) -> (M·K·W²,)`` of one cluster (as
    ``_fit._residual_fn``), its members' parameters, scales, fitted mask and pixel mask."""
    n = q.shape[0]
    live = members < n
    safe = jnp.minimum(members, n - 1)
    q_c, st_c, sc = q[safe], st_all[safe], scales[safe]
    fit = live & ~frozen[safe]
    r, area = settings.radius, settings.pixel_area
    pix = jax.vmap(lambda s: patch_pixels(s, r))(st_c)  # (M, K, W2, 2)
    mask = _union_mask(pix, st_c, live, r, views.shape[1:])
    # (M' member, M pixel owner, K, W2): each member's current image on every member's patch
    own = jax.vmap(lambda s, p: jax.vmap(lambda x: own_image(x, s, p, settings))(pix))(st_c, q_c)
    own = jnp.sum(own * live[:, None, None, None], axis=0)
    data = (jax.vmap(lambda p: sample(views - total, p))(pix) + own) * mask
    ref = jnp.sum(jnp.where(live, peak(sc[:, 3], sc[:, 4], area), 0.0)) / jnp.maximum(
        jnp.sum(live), 1
    )
    keep = fit.astype(jnp.float32)[:, None]

    def fn(y, _):
        p = q_c + y * sc * keep
        st = jax.vmap(lambda x: project_views(projector, uv, x, resample))(p[:, :3])  # (M, K, 2)
        img = gaussian(
            pix[:, None],
            st[None, :, :, None, :],
            (p[:, 3] * live)[None, :, None, None],
            p[:, 4][None, :, None, None],
            area,
        )  # (M pixel owner, M' member, K, W2)
        return ((jnp.sum(img, axis=1) - data) * mask).ravel() / ref

    return fn, q_c, sc, fit, mask, pix


def _fit_one(q, members, views, total, st_all, uv, projector, scales, frozen, settings, resample):
    """New parameters ``(M, 5)`` of one cluster ``members`` (``N``: padding)."""
    fn, q_c, sc, fit, _, _ = _problem(
        q, members, views, total, st_all, uv, projector, scales, frozen, settings, resample
    )
    solver = optx.LevenbergMarquardt(rtol=_RTOL, atol=_ATOL)
    y0 = jnp.zeros_like(q_c)
    y = optx.least_squares(fn, solver, y0, max_steps=settings.iterations, throw=False).value
    new = q_c + jnp.concatenate([jnp.clip(y[:, :3], -1.0, 1.0), y[:, 3:]], axis=1) * sc
    lo, hi = settings.sigma_bounds()
    new = jnp.concatenate(
        [new[:, :3], jnp.maximum(new[:, 3:4], 0.0), jnp.clip(new[:, 4:], lo, hi)], axis=1
    )
    return jnp.where(fit[:, None], new, q_c)


def fit_clusters(
    q: Float[ArrayLike, "N 5"],
    idx: Int[ArrayLike, "G M"],
    views: Float[ArrayLike, "K T S"],
    uv: Float[ArrayLike, "K 2"],
    projector,
    scales: Float[ArrayLike, "N 5"],
    settings,
    resample: int,
    frozen: Bool[ArrayLike, " N"],
) -> Float[ArrayLike, "N 5"]:
    """All particles' parameters ``q`` (x, y, z mm, intensity, σ px) with the clusters ``idx``
    (``N``: padding) of one colour fitted jointly against the views minus all particles outside
    them; ``frozen`` (duplicates) stay as they are."""
    st, total = scene(q, views, uv, projector, settings, resample)

    def one(members):
        return _fit_one(
            q, members, views, total, st, uv, projector, scales, frozen, settings, resample
        )

    new = jax.vmap(one)(idx)  # (G, M, 5)
    return q.at[idx.ravel()].set(new.reshape(-1, 5), mode="drop")


def cluster_covariance(
    q: Float[ArrayLike, "N 5"],
    cov: Float[ArrayLike, "N 3 3"],
    idx: Int[ArrayLike, "C G M"],
    views: Float[ArrayLike, "K T S"],
    uv: Float[ArrayLike, "K 2"],
    projector,
    scales: Float[ArrayLike, "N 5"],
    settings,
    resample: int,
    frozen: Bool[ArrayLike, " N"],
    noise: Float[ArrayLike, ""],
) -> Float[ArrayLike, "N 3 3"]:
    """``cov`` (mm²) with each fitted cluster member's position covariance replaced by its block
    of the cluster's joint covariance (``_covariance.covariance`` of the joint Jacobian, views
    as clusters), at the final parameters ``q``, times the cluster's reduced χ² against the
    pixel ``noise`` σ where above 1 (``_covariance.chi2_scale``)."""
    st, total = scene(q, views, uv, projector, settings, resample)

    def one(members):
        fn, q_c, sc, fit, mask, pix = _problem(
            q, members, views, total, st, uv, projector, scales, frozen, settings, resample
        )
        m, k = mask.shape[0], mask.shape[1]
        y = jnp.zeros_like(q_c)
        r = fn(y, None).reshape(m, k, -1)
        jac = jax.jacfwd(fn)(y, None).reshape(m, k, -1, 5 * m)  # scaled units
        # views first, as ``covariance`` expects; the unfitted parameters' columns pinned
        jac = jnp.moveaxis(jac, 1, 0).reshape(-1, 5 * m)
        r = jnp.moveaxis(r, 1, 0).reshape(-1)
        pin = jnp.repeat(~fit, 5).astype(jnp.float32)
        live = members < q.shape[0]
        ref = jnp.sum(jnp.where(live, peak(sc[:, 3], sc[:, 4], settings.pixel_area), 0.0))
        ref = ref / jnp.maximum(jnp.sum(live), 1)  # as ``_problem``'s residual scale
        kind = settings.covariance
        if kind == "neighbours":  # unmodelled particles around the cluster's mean position
            w = live.astype(jnp.float32) / jnp.maximum(jnp.sum(live), 1)
            mean = jnp.sum(q_c * w[:, None], axis=0)
            sc_m = jnp.sum(sc * w[:, None], axis=0)
            lim = depth_range(q[:, 2], q[:, 3], mean[2], sc_m[2])
            xi = neighbour_grid(mean[:3], sc_m[:2], lim, 2 * settings.radius + REACH)
            img = patch_images(
                projector, uv, resample, pix, mask, mean[4], ref, settings.pixel_area
            )
            full = neighbour_covariance(jac, r, jnp.sum(mask), xi, img, noise / ref, pin=pin)
        else:
            mask_v = jnp.moveaxis(mask, 1, 0).reshape(k, -1)
            full = covariance(jac, r, mask_v, kind, pin=pin)
        blocks = jnp.stack([full[5 * i : 5 * i + 3, 5 * i : 5 * i + 3] for i in range(m)])
        dof = jnp.sum(mask) - 5.0 * jnp.sum(fit)
        chi2 = chi2_scale(jnp.sum(r**2) * ref**2, dof, noise, kind)
        return blocks * sc[:, :3, None] * sc[:, None, :3] * chi2, fit

    blocks, fit = jax.vmap(jax.vmap(one))(idx)  # (C, G, M, 3, 3), (C, G, M)
    target = jnp.where(fit, idx, q.shape[0]).ravel()
    return cov.at[target].set(blocks.reshape(-1, 3, 3), mode="drop")
