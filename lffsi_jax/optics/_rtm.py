"""Paraxial ray-transfer matrices (2×2, per transverse axis).

A ray state is ``(x, θ)``: transverse position (mm) and slope dx/dw, where w is the
axial coordinate increasing towards the sensor. The optics are rotationally
symmetric, so the same matrix acts on the x and the y components independently.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import ArrayLike, Float


def free_space(distance: ArrayLike) -> Float[ArrayLike, "2 2"]:
    """Propagation over ``distance`` (mm) in a homogeneous medium."""
    d = jnp.asarray(distance, dtype=jnp.result_type(float, distance))
    one, zero = jnp.ones_like(d), jnp.zeros_like(d)
    return jnp.stack([jnp.stack([one, d]), jnp.stack([zero, one])])


def thin_lens(focal_length: ArrayLike) -> Float[ArrayLike, "2 2"]:
    """Thin lens of focal length ``focal_length`` (mm, positive = converging)."""
    f = jnp.asarray(focal_length, dtype=jnp.result_type(float, focal_length))
    one, zero = jnp.ones_like(f), jnp.zeros_like(f)
    return jnp.stack([jnp.stack([one, zero]), jnp.stack([-1.0 / f, one])])


def flat_interface(n_from: ArrayLike, n_to: ArrayLike) -> Float[ArrayLike, "2 2"]:
    """Refraction at a flat interface from index ``n_from`` into ``n_to`` (Snell, paraxial)."""
    n1 = jnp.asarray(n_from, dtype=jnp.result_type(float, n_from))
    n2 = jnp.asarray(n_to, dtype=n1.dtype)
    one, zero = jnp.ones_like(n1), jnp.zeros_like(n1)
    return jnp.stack([jnp.stack([one, zero]), jnp.stack([zero, n1 / n2])])


def compose(*matrices: Float[ArrayLike, "2 2"]) -> Float[ArrayLike, "2 2"]:
    """Matrix of the elements traversed in the given order (first argument first)."""
    out = jnp.eye(2, dtype=matrices[0].dtype)
    for m in matrices:
        out = m @ out
    return out


def apply(matrix: Float[ArrayLike, "2 2"], x: ArrayLike, slope: ArrayLike):
    """Apply ``matrix`` to the ray state ``(x, slope)``; broadcasts over trailing shapes."""
    return matrix[0, 0] * x + matrix[0, 1] * slope, matrix[1, 0] * x + matrix[1, 1] * slope
