"""Robust POD separation: particle-free surface modes, the particles' temporal mean restored, and
the particle stack soft-thresholded at its own per-pixel noise level. Block-local kernels.

Plain POD (``surface = U_k U_kᵀ X``) fails in two ways when particles are bright and slow:

1. Mode 1 ≈ the temporal mean image, which holds the particles' mean glow ``m_p`` too, so
   ``X − U_k U_kᵀ X`` has every particle lowered by ``m_p`` and the glow sits in the surface.
   Particles light a pixel less than half of the time, so the per-pixel temporal median of the
   residual is ``−m_p`` (plus the surface error): subtracting it restores the mean.
2. Particle energy that correlates with the surface's temporal modes leaks into ``U_k``.
   Alternating passes fix this: the particle estimate ``P = max(R − med_t R, 0)`` is taken out
   of the frames, ``Y = X − P``, and the surface modes are recomputed from ``Y``'s correlation
   (``U⁽ʲ⁾`` from ``Y⁽ʲ⁾``; ``Y⁽⁰⁾ = X``). Each pass recomputes the chain ``Y⁽ʲ⁾`` of a pixel block
   from the previous modes (cheap ``n×k`` products), so nothing but the modes is stored.

Output with the last modes ``U``: ``L = U Uᵀ Y``, ``R = X − L``, ``D = R − med_t R``,
``surface = L + med_t R``, ``particles = max(D − c·σ, 0)`` with ``σ = 1.4826·med_t|D|`` the
per-pixel robust noise level (``c = threshold``; 0 keeps all positive residual).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

MAD_TO_SIGMA = 1.4826  # σ of a Gaussian = 1.4826 × its median absolute deviation


def _project(u, yb):
    a = jax.lax.dot_general(u, yb, (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32)
    return jnp.dot(u, a, preferred_element_type=jnp.float32)


def _residual(xb, u, yb):
    """(L, R, med_t R) for surface modes ``u`` fitted to the particle-free frames ``yb``."""
    low = _project(u, yb)
    r = xb - low
    return low, r, jnp.median(r, axis=0)


def _clean(xb: Float[Array, "n b"], us: Float[Array, "j n k"]) -> Float[Array, "n b"]:
    """``Y⁽ʲ⁾`` of a block: ``X`` minus the particle estimate of each of the ``j`` mode sets."""

    def step(yb, u):
        _, r, med = _residual(xb, u, yb)
        return xb - jnp.maximum(r - med[None, :], 0.0), None

    return jax.lax.scan(step, xb, us)[0]


def _clean_block(xb, us):
    xb = xb.astype(jnp.float32)
    return _clean(xb, us.astype(jnp.float32))


def _robust_split(xb, us, threshold):
    xb = xb.astype(jnp.float32)
    us = us.astype(jnp.float32)
    low, r, med = _residual(xb, us[-1], _clean(xb, us[:-1]))
    d = r - med[None, :]
    sigma = MAD_TO_SIGMA * jnp.median(jnp.abs(d), axis=0)
    return low + med[None, :], jnp.maximum(d - threshold * sigma[None, :], 0.0)


clean_block = jax.jit(_clean_block)
clean_block.__doc__ = """Particle-free frames ``Y⁽ʲ⁾`` ``(n, b)`` of a pixel block ``X_b`` given the
mode sets ``U⁽⁰⁾…U⁽ʲ⁻¹⁾`` stacked as ``(j, n, k)`` (``j = 0``: ``X_b`` itself)."""
robust_split_block = jax.jit(_robust_split)
robust_split_block.__doc__ = """Streaming step: ``(surface_b, particles_b)`` of a pixel block
``(n, b)`` from the mode sets ``(j + 1, n, k)`` (the last one separates) and the traced float
``threshold`` (units of the per-pixel noise σ); see the module docstring."""
