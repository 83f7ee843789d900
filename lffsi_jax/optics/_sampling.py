"""Sample patterns over the main-lens aperture and over pixel × lenslet étendue."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float, PRNGKeyArray

_GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def disc_samples(
    key: PRNGKeyArray, n: int, radius, sampling: str = "stratified"
) -> Float[ArrayLike, "n 2"]:
    """``n`` points uniform over a disc of ``radius`` (mm).

    ``"stratified"``: a sunflower (Fibonacci) pattern with a random rotation and radial
    jitter; ``"random"``: independent uniform points.
    """
    if sampling == "random":
        k1, k2 = jax.random.split(key)
        r = radius * jnp.sqrt(jax.random.uniform(k1, (n,)))
        phi = 2 * jnp.pi * jax.random.uniform(k2, (n,))
    elif sampling == "stratified":
        k1, k2 = jax.random.split(key)
        jitter = jax.random.uniform(k1, (n,))
        r = radius * jnp.sqrt((jnp.arange(n) + jitter) / n)
        phi = jnp.arange(n) * _GOLDEN_ANGLE + 2 * jnp.pi * jax.random.uniform(k2, ())
    else:
        raise ValueError(f"sampling must be 'stratified' or 'random', got {sampling!r}")
    return jnp.stack([r * jnp.cos(phi), r * jnp.sin(phi)], axis=-1)


def quasi_random(n: int, dim: int) -> Float[ArrayLike, "n dim"]:
    """Additive-recurrence low-discrepancy points in [0, 1)^dim (Roberts' R_d sequence)."""
    phi = 2.0
    for _ in range(64):  # root of x^(d+1) = x + 1
        phi = (1.0 + phi) ** (1.0 / (dim + 1))
    alpha = jnp.asarray([(1.0 / phi) ** (k + 1) for k in range(dim)])
    return jnp.mod(0.5 + jnp.arange(1, n + 1)[:, None] * alpha[None, :], 1.0)


def hash_uniform(i, j, seed, salt: int) -> Float[ArrayLike, "..."]:
    """Deterministic uniform [0, 1) from integer indices ``i, j`` and a ``seed`` (PCG-style
    integer hash): cheap per-pixel randomness without a PRNG key per pixel."""
    x = (jnp.asarray(i).astype(jnp.uint32) * jnp.uint32(0x8DA6B343)) ^ (
        jnp.asarray(j).astype(jnp.uint32) * jnp.uint32(0xD8163841)
    )
    x = (
        x
        ^ (jnp.asarray(seed).astype(jnp.uint32) * jnp.uint32(0xCB1AB31F))
        ^ jnp.uint32(salt * 0x9E3779B9 & 0xFFFFFFFF)
    )
    for _ in range(2):
        x = x * jnp.uint32(747796405) + jnp.uint32(2891336453)
        x = ((x >> ((x >> 28) + 4)) ^ x) * jnp.uint32(277803737)
        x = (x >> 22) ^ x
    return (x >> 8).astype(jnp.float32) / float(1 << 24)
