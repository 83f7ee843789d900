"""Velocity gradients and vorticity on a regular vector grid (central differences)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike


def velocity_gradient(
    velocity: Float[ArrayLike, "..."],  # (nz, ny, nx, 3), validated with a message
    spacing,
) -> Float[ArrayLike, "nz ny nx 3 3"]:
    """``G[..., a, b] = ∂u_a/∂x_b`` for ``velocity = (u, v, w)`` on a grid with axes (z, y, x).

    spacing: grid spacing, mm: one number or ``(dx, dy, dz)``. Second-order central
    differences inside, first-order one-sided at the faces (``jnp.gradient``). Units: velocity
    units per mm (1/frame for mm/frame).
    """
    if velocity.ndim != 4 or velocity.shape[-1] != 3:
        raise ValueError(f"velocity must be (nz, ny, nx, 3), got {velocity.shape}")
    if min(velocity.shape[:3]) < 2:
        raise ValueError(
            f"need at least 2 vectors along each axis for gradients, got {velocity.shape[:3]}"
        )
    h = jnp.broadcast_to(jnp.asarray(spacing, velocity.dtype), (3,))
    # array axis 2 is x, 1 is y, 0 is z
    d = [jnp.gradient(velocity, h[b], axis=2 - b) for b in range(3)]  # each (…, 3): ∂u_·/∂x_b
    return jnp.stack(d, axis=-1)


def vorticity(velocity: Float[ArrayLike, "..."], spacing) -> Float[ArrayLike, "nz ny nx 3"]:
    """ω = ∇ × u, (ω_x, ω_y, ω_z); units velocity/mm (1/frame for mm/frame)."""
    g = velocity_gradient(velocity, spacing)
    return jnp.stack(
        [g[..., 2, 1] - g[..., 1, 2], g[..., 0, 2] - g[..., 2, 0], g[..., 1, 0] - g[..., 0, 1]],
        axis=-1,
    )


def to_physical(per_frame, frame_rate_hz: FloatLike | None):
    """mm/frame → mm/s (or 1/frame → 1/s) when the frame rate is known; unchanged otherwise."""
    if frame_rate_hz is None:
        return per_frame
    if not frame_rate_hz > 0:
        raise ValueError(f"frame rate must be positive (Hz), got {frame_rate_hz}")
    return per_frame * frame_rate_hz
