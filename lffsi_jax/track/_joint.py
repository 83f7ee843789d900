"""Joint fit of a cluster of overlapping particles (``_cluster.py``): the positions,
intensities and image σ of all its members (at most ``M``, padded and masked: static shapes)
are fitted together by one Levenberg–Marquardt on the union of their patches (a pixel two
patches share counted once), against the views less every particle outside the cluster, with
the model the sum of the members' images. Where the one-by-one sweeps only converge at ≈ 0.8×
per sweep on two overlapping particles (each fit sees the other's current error as data), the
joint fit resolves their shared light in one step. Vmapped over the clusters of a colour group,
inside the jitted refinement (``_fit.py``); the same scaled parameters, step limit and bounds
as the single fit."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import ArrayLike, Bool, Float, Int

from lffsi_jax.track._model import gaussian, inside, patch_pixels, peak, project_views, sample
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


def fit_cluster(
    q: Float[ArrayLike, "N 5"],
    members: Int[ArrayLike, " M"],
    views: Float[ArrayLike, "K T S"],
    total: Float[ArrayLike, "K T S"],
    st_all: Float[ArrayLike, "N K 2"],
    uv: Float[ArrayLike, "K 2"],
    projector,
    scales: Float[ArrayLike, "N 5"],
    frozen: Bool[ArrayLike, " N"],
    settings,
    resample: int,
    bounds: tuple,
) -> Float[ArrayLike, "M 5"]:
    """New parameters ``(M, 5)`` (x, y, z mm, intensity, σ px) of one cluster ``members``
    (``N``: padding); ``q``: all particles' parameters, ``total``: their rendering, ``st_all``
    their projections; ``frozen``: duplicates, kept as they are; ``bounds``: σ's (lo, hi)."""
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
        model = jnp.sum(img, axis=1)
        return ((model - data) * mask).ravel() / ref

    y0 = jnp.zeros_like(q_c)
    solver = optx.LevenbergMarquardt(rtol=_RTOL, atol=_ATOL)
    y = optx.least_squares(fn, solver, y0, max_steps=settings.iterations, throw=False).value
    new = q_c + jnp.concatenate([jnp.clip(y[:, :3], -1.0, 1.0), y[:, 3:]], axis=1) * sc
    lo, hi = bounds
    new = jnp.concatenate(
        [new[:, :3], jnp.maximum(new[:, 3:4], 0.0), jnp.clip(new[:, 4:], lo, hi)], axis=1
    )
    return jnp.where(fit[:, None], new, q_c)
