"""The covariance of a fit among particles the scene lacks: the unmodelled light ``e`` of the
patch is taken as the images of unit particles at random positions ``ξ`` (a Poisson field of
density × mean square light ``λ``, uniform over the patch's lateral reach and the depth range
of the frame's fitted particles) plus white pixel noise ``σ_n``, so
``E[e eᵀ] = λ Σ_ξ g_ξ g_ξᵀ + σ_n² I`` (``g_ξ``: the image of ``ξ`` on the patch, all views).
A neighbour's light is then coherent across the views (the same particle lights them all),
which a sandwich over views (independent clusters) cannot hold, and the fit absorbs the part
of it its Jacobian spans, which no residual shows. The error ``δ = A⁻¹ Jᵀ e`` has
``E[δ δᵀ] = σ_n² A⁻¹ + λ A⁻¹ (Σ_ξ t_ξ t_ξᵀ) A⁻¹`` (``t_ξ = Jᵀ g_ξ``), and the residual
``(I − H) e`` has ``E|r|² = σ_n² (m − P) + λ Σ_ξ |(I − H) g_ξ|²``: ``λ`` is its method-of-moments
estimate from the fit's own residual sum of squares (≥ 0), no free parameter; under pure
noise ``λ ≈ 0`` and the covariance is ``σ_n² (JᵀJ)⁻¹``. The grid's volume element cancels
between the two sums. The mean of the neighbours' light (a uniform background) is left out."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import ArrayLike, Float

from lffsi_jax.track._model import gaussian, project_views

DEPTHS = 8  # depth samples of ξ (each a scan step per lateral row)
REACH = 4  # ξ reach beyond the patch, view px: 3σ of a 0.8-px image plus a pixel of parallax


def neighbour_grid(
    centre: Float[ArrayLike, "3"],
    px_mm: Float[ArrayLike, "2"],
    z_range: Float[ArrayLike, "2"],
    lateral: int,
) -> Float[ArrayLike, "C n 3"]:
    """Positions ``ξ`` mm ``(DEPTHS · (2L + 1), 2L + 1, 3)``: a square of ``2L + 1`` view px
    (``px_mm``: mm per view px along x, y) per side around ``centre`` laterally, at
    ``DEPTHS`` depths over ``z_range`` mm; chunked by depth and lateral row."""
    o = jnp.arange(-lateral, lateral + 1, dtype=jnp.float32)
    z = jnp.linspace(z_range[0], z_range[1], DEPTHS)
    zz, yy, xx = jnp.meshgrid(z, o, o, indexing="ij")  # (D, 2L+1, 2L+1)
    xi = jnp.stack(
        [centre[0] + xx * px_mm[0], centre[1] + yy * px_mm[1], zz], axis=-1
    )  # (D, 2L+1, 2L+1, 3)
    return xi.reshape(-1, 2 * lateral + 1, 3)


def depth_range(
    z: Float[ArrayLike, " N"],
    light: Float[ArrayLike, " N"],
    z_p: Float[ArrayLike, ""],
    z_px: Float[ArrayLike, ""],
) -> Float[ArrayLike, "2"]:
    """Depth range mm of the unmodelled particles around a particle at depth ``z_p``: that of
    the frame's particles with light (``light > 0``), widened to at least ``± z_px`` (mm of
    depth per view px of image motion) around ``z_p``."""
    lit = light > 0
    lo = jnp.min(jnp.where(lit, z, jnp.inf))
    hi = jnp.max(jnp.where(lit, z, -jnp.inf))
    return jnp.stack([jnp.minimum(lo, z_p - z_px), jnp.maximum(hi, z_p + z_px)])


def neighbour_covariance(
    jac: Float[ArrayLike, "m P"],
    r: Float[ArrayLike, " m"],
    n_pix: Float[ArrayLike, ""],
    xi: Float[ArrayLike, "C n 3"],
    images: Callable,
    noise: Float[ArrayLike, ""],
    pin: Float[ArrayLike, " P"] | None = None,
) -> Float[ArrayLike, "P P"]:
    """Parameter covariance ``σ_n² A⁻¹ + λ A⁻¹ (Σ_ξ t_ξ t_ξᵀ) A⁻¹`` (module docstring) of a
    patch fit with Jacobian ``jac``, residual ``r`` (``m`` pixels, ``n_pix`` of them in the
    views) and pixel ``noise`` σ, in the units of ``r``; ``images``: positions ``(n, 3)`` →
    unit-intensity images ``(n, m)`` on the patch (as ``r``), scanned over the chunks of
    ``xi``; ``pin`` as ``_covariance.covariance``."""
    n_p = jac.shape[1]
    pin = jnp.zeros(n_p, jnp.float32) if pin is None else pin
    a_inv = jnp.linalg.inv(jac.T @ jac + jnp.diag(pin))

    def body(acc, x):
        g = images(x)  # (n, m)
        t = g @ jac  # (n, P)
        seen = jnp.sum(g**2) - jnp.einsum("np,pq,nq->", t, a_inv, t)  # Σ |(I − H) g|²
        return (acc[0] + t.T @ t, acc[1] + seen), None

    zero = (jnp.zeros((n_p, n_p), jnp.float32), jnp.zeros((), jnp.float32))
    (tt, seen), _ = lax.scan(body, zero, xi)
    excess = jnp.sum(r**2) - noise**2 * jnp.maximum(n_pix - (n_p - jnp.sum(pin)), 1.0)
    lam = jnp.maximum(excess, 0.0) / jnp.maximum(seen, 1e-30)
    return noise**2 * a_inv + lam * (a_inv @ tt @ a_inv)


def patch_images(projector, uv, resample: int, pix, mask, sigma, ref, area: bool) -> Callable:
    """Positions ``(n, 3)`` mm → images ``(n, m)`` of unit-intensity particles of image σ
    ``sigma`` px on the patch pixels ``pix (..., K, W2, 2)`` (``mask`` 1 where counted), over
    the reference peak ``ref`` (the fit's residual scale); a leading member axis of a cluster's
    patches is put after the views (``_joint.cluster_covariance``'s order)."""
    lead = pix.ndim - 3

    def images(x):
        st = jax.vmap(lambda p: project_views(projector, uv, p, resample))(x)  # (n, K, 2)
        st = st.reshape(st.shape[:1] + (1,) * lead + st.shape[1:2] + (1, 2))
        g = gaussian(pix[None], st, 1.0, sigma, area) * mask[None]  # (n, ..., K, W2)
        if lead:
            g = jnp.moveaxis(g, -2, 1)  # views first: (n, K, M, W2)
        return g.reshape(x.shape[0], -1) / ref

    return images
