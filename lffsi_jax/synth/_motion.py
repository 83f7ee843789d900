"""Structure motion profiles: depth of a plate (mm) against time (s)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike


def sinusoidal(
    t: ArrayLike, z_min: FloatLike, z_max: FloatLike, frequency: FloatLike, phase: FloatLike = 0.0
) -> Float[ArrayLike, "..."]:
    """Oscillation between ``z_min`` and ``z_max`` (mm) at ``frequency`` (Hz), starting at z_min."""
    t = jnp.asarray(t, dtype=float)
    mid, amp = 0.5 * (z_min + z_max), 0.5 * (z_max - z_min)
    return mid - amp * jnp.cos(2 * jnp.pi * frequency * t + phase)


def trapezoidal(
    t: ArrayLike,
    z_min: FloatLike,
    z_max: FloatLike,
    v_max: FloatLike = 10.0,
    a_max: FloatLike = 35.0,
) -> Float[ArrayLike, "..."]:
    """Back-and-forth stage move between ``z_min`` and ``z_max`` (mm) with a trapezoidal
    velocity profile: peak velocity ``v_max`` (mm/s), acceleration ``a_max`` (mm/s²).

    Returns the position at times ``t`` (s); the motion is periodic (out and back).
    """
    t = jnp.asarray(t, dtype=float)
    stroke = z_max - z_min
    t_acc = v_max / a_max
    d_acc = 0.5 * a_max * t_acc**2
    # triangular profile if the stroke is too short to reach v_max
    t_acc = jnp.where(2 * d_acc > stroke, jnp.sqrt(stroke / a_max), t_acc)
    v_pk = a_max * t_acc
    d_acc = 0.5 * a_max * t_acc**2
    t_cruise = (stroke - 2 * d_acc) / v_pk
    t_leg = 2 * t_acc + t_cruise
    tau = jnp.mod(t, 2 * t_leg)
    outward = tau < t_leg
    s = jnp.where(outward, tau, tau - t_leg)
    dist = jnp.where(
        s < t_acc,
        0.5 * a_max * s**2,
        jnp.where(
            s < t_acc + t_cruise,
            d_acc + v_pk * (s - t_acc),
            stroke - 0.5 * a_max * (t_leg - s) ** 2,
        ),
    )
    return jnp.where(outward, z_min + dist, z_max - dist)


def trapezoidal_period(
    z_min: FloatLike, z_max: FloatLike, v_max: FloatLike = 10.0, a_max: FloatLike = 35.0
) -> float:
    """Period (s) of the out-and-back trapezoidal move."""
    stroke = z_max - z_min
    t_acc = v_max / a_max
    if a_max * t_acc**2 > stroke:
        t_acc = (stroke / a_max) ** 0.5
        return 4 * t_acc
    return 2 * (2 * t_acc + (stroke - a_max * t_acc**2) / (a_max * t_acc))
