"""Surface motion: velocity of a time series of surfaces by finite differences."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float


@eqx.filter_jit
def surface_velocity(heights: Float[ArrayLike, "n_t ..."], dt) -> Float[ArrayLike, "n_t ..."]:
    """dz/dt of surfaces sampled at equal time steps ``dt`` (s): second-order central
    differences inside and second-order one-sided differences at the two ends (mm/s for
    heights in mm); with only 2 surfaces, the first-order difference for both. NaN heights give
    NaN velocities there. ``dt`` is traced (a new frame rate does not recompile)."""
    z = jnp.asarray(heights)
    if z.shape[0] < 2:
        raise ValueError(f"surface_velocity needs at least 2 surfaces, got {z.shape[0]}")
    dt = jnp.asarray(dt, z.dtype)
    if z.shape[0] == 2:
        d = (z[1] - z[0]) / dt
        return jnp.stack([d, d])
    inner = (z[2:] - z[:-2]) / (2.0 * dt)
    first = (-3.0 * z[0] + 4.0 * z[1] - z[2]) / (2.0 * dt)
    last = (3.0 * z[-1] - 4.0 * z[-2] + z[-3]) / (2.0 * dt)
    return jnp.concatenate([first[None], inner, last[None]], axis=0)
