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
   from the previous modes (cheap ``n×k`` products); the chain's per-pixel medians, the costly
   part, are computed once and kept (``medians``: one ``(b,)`` vector per mode set and block, i.e.
   one float per pixel and mode set, not a stack).

Output with the last modes ``U``: ``L = U Uᵀ Y``, ``R = X − L``, ``D = R − med_t R``,
``surface = L + med_t R``, ``particles = max(D − c·σ, 0)`` with ``σ = 1.4826·med_t|D|`` the
per-pixel robust noise level (``c = threshold``; 0 keeps all positive residual).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float, Real

from lffsi_jax._types import FloatLike, NumArray

MAD_TO_SIGMA = 1.4826  # σ of a Gaussian = 1.4826 × its median absolute deviation


@jax.jit
def _project(u, yb):
    a = jax.lax.dot_general(u, yb, (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32)
    return jnp.dot(u, a, preferred_element_type=jnp.float32)


def _median(a: NumArray) -> np.ndarray:
    """Per-pixel temporal median on the host: NumPy's introselect is 5–25× faster than XLA's CPU
    sort (60×150k block: 0.5 s against 2.8 s)."""
    return np.median(a, axis=0)


def _residual(xb, u, yb, medians: list, i: int):
    """(L, R, med_t R) for surface modes ``u`` fitted to the particle-free frames ``yb``; the
    median is ``medians[i]`` when the block's list holds it, else computed and appended."""
    low = np.asarray(_project(u, yb))
    r = xb - low
    if len(medians) <= i:
        medians.append(_median(r))
    return low, r, medians[i]


def clean_block(
    xb: Float[ArrayLike, "n b"], us: Float[ArrayLike, "j n k"], medians: list | None = None
) -> np.ndarray:
    """Particle-free frames ``Y⁽ʲ⁾`` ``(n, b)`` of a pixel block ``X_b`` given the mode sets
    ``U⁽⁰⁾…U⁽ʲ⁻¹⁾`` stacked as ``(j, n, k)`` (``j = 0``: ``X_b`` itself). ``medians``: this
    block's list of the chain's medians, filled on first use and read after (None: computed)."""
    xb = np.asarray(xb, np.float32)
    medians = [] if medians is None else medians
    yb = xb
    for i, u in enumerate(jnp.asarray(us, jnp.float32)):
        _, r, med = _residual(xb, u, yb, medians, i)
        yb = xb - np.maximum(r - med[None, :], 0.0)
    return yb


def robust_split_block(
    xb: Real[ArrayLike, "n b"],
    us: Float[ArrayLike, "j n k"],
    threshold: FloatLike,
    medians: list | None = None,
):
    """Streaming step: ``(surface_b, particles_b)`` of a pixel block ``(n, b)`` from the mode sets
    ``(j + 1, n, k)`` (the last one separates) and ``threshold`` (units of the per-pixel noise σ);
    ``medians`` as in :func:`clean_block`; see the module docstring."""
    xb = np.asarray(xb, np.float32)
    us = jnp.asarray(us, jnp.float32)
    medians = [] if medians is None else medians
    yb = clean_block(xb, us[:-1], medians)
    low, r, med = _residual(xb, us[-1], yb, medians, us.shape[0] - 1)
    d = r - med[None, :]
    sigma = MAD_TO_SIGMA * _median(np.abs(d))
    return low + med[None, :], np.maximum(d - np.float32(threshold) * sigma[None, :], 0.0)
