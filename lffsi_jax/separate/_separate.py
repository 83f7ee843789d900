"""Surface = reconstruction from the first ``k`` POD modes; particles = the rest, clipped at 0."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float


def _split(xb, u):
    xb = xb.astype(jnp.float32)
    a = jax.lax.dot_general(
        u, xb, (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32
    )  # k×b
    surface = jnp.dot(u, a, preferred_element_type=jnp.float32)
    return surface, jnp.maximum(xb - surface, 0.0)


split_block = jax.jit(_split)
split_block.__doc__ = """Streaming step: ``(surface_b, particles_b)`` of a pixel block ``(n, b)``
given the surface temporal modes ``U_k`` ``(n, k)``: ``S = U_k U_kᵀ X_b``,
``P = max(X_b − S, 0)``."""


@eqx.filter_jit
def separate(
    x: Float[ArrayLike, "n ..."], temporal: Float[ArrayLike, "n k"], *, renormalise: bool = False
) -> tuple[Float[ArrayLike, "n ..."], Float[ArrayLike, "n ..."]]:
    """Split frames (raw plenoptic ``(n, H, W)``, perspective views ``(n, V, H, W)``, or any
    ``(n, ...)``) into surface and particle images with the surface temporal modes ``U_k``.

    ``surface = U_k U_kᵀ X`` (float, unclipped); ``particles = max(X − surface, 0)``. With
    ``renormalise`` the particle stack is scaled so its maximum equals the input's maximum (the
    mean particle glow that mode 1 absorbed lowers particle peaks; scaling restores the range).
    """
    if x.ndim < 2 or temporal.ndim != 2 or temporal.shape[0] != x.shape[0]:
        raise ValueError(
            f"separate: frames {x.shape} and temporal modes {temporal.shape} must share "
            "the first (frame) axis; pass pod.temporal[:, :k]"
        )
    flat = x.reshape(x.shape[0], -1)
    surface, particles = _split(flat, temporal.astype(jnp.float32))
    if renormalise:
        particles = particles * renormalise_scale(jnp.max(flat), jnp.max(particles))
    return surface.reshape(x.shape), particles.reshape(x.shape)


def renormalise_scale(x_max, p_max):
    """Scale that maps the particle maximum ``p_max`` onto the input maximum ``x_max`` (1 if 0)."""
    return jnp.where(p_max > 0, x_max / jnp.where(p_max > 0, p_max, 1.0), 1.0).astype(jnp.float32)
