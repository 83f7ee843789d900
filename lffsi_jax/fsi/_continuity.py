"""The paper's continuity estimate of the out-of-plane velocity: w = −∫ ∂u/∂x dz (∂v/∂y = 0)."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike


@partial(jax.jit, static_argnames="start")
def continuity_w(
    u: Float[ArrayLike, "nz ny nx"],
    dx: FloatLike,
    dz: FloatLike,
    *,
    w0: Float[ArrayLike, "ny nx"] | float = 0.0,
    start: str = "first",
) -> Float[ArrayLike, "nz ny nx"]:
    """w from incompressibility with ∂v/∂y assumed 0: ∂w/∂z = −∂u/∂x, integrated along z.

    u: streamwise velocity on a uniform grid (any unit per time); dx, dz: spacings, mm.
    w0: w on the starting slice (e.g. the surface velocity there, or 0 at a wall);
    start: ``"first"`` integrates from z[0] upwards, ``"last"`` from z[-1] downwards.
    ∂u/∂x: second-order central differences (one-sided at the edges); ∫ dz: trapezoidal rule.
    """
    if u.ndim != 3:
        raise ValueError(f"u must be (nz, ny, nx), got {u.shape}")
    if start not in ("first", "last"):
        raise ValueError(f"start must be 'first' or 'last', got {start!r}")
    dudx = jnp.gradient(u, dx, axis=2)
    if start == "last":
        dudx = dudx[::-1]
    steps = 0.5 * (dudx[1:] + dudx[:-1]) * dz
    integral = jnp.concatenate([jnp.zeros_like(dudx[:1]), jnp.cumsum(steps, axis=0)], axis=0)
    w0 = jnp.broadcast_to(jnp.asarray(w0, u.dtype), u.shape[1:])[None]
    if start == "first":
        return w0 - integral
    return (w0 + integral)[::-1]  # w(z) = w(z_last) + ∫_z^{z_last} ∂u/∂x dz'
