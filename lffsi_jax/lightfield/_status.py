"""Per-lenslet status from the white image's microimage light (codes of ``_grid.STATUS``).

A lenslet is judged against its neighbourhood (the median light of the on-sensor lenslets
within ±2 lenslets), so a smooth vignetting fall-off towards the corners flags nothing while a
dusty or dead lenslet stands out; a neighbourhood that is itself below the lit level is ``dark``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import ArrayLike, Bool, Float, Int

from lffsi_jax.lightfield._grid import STATUS

DIM = 0.75  # light / neighbourhood median below this: "dim"
MISSING = 0.25  # below this: "missing"
_REACH = 2  # neighbourhood half-width, lenslets


def local_median(
    light: Float[ArrayLike, "n_t n_s"], use: Bool[ArrayLike, "n_t n_s"]
) -> Float[ArrayLike, "n_t n_s"]:
    """Median of ``light`` over the ``use`` lenslets within ±2 lenslets (NaN where none)."""
    n_t, n_s = light.shape
    r = _REACH
    p = jnp.pad(jnp.where(use, light, jnp.nan), r, constant_values=jnp.nan)
    stack = jnp.stack(
        [
            p[r + dt : r + dt + n_t, r + ds : r + ds + n_s]
            for dt in range(-r, r + 1)
            for ds in range(-r, r + 1)
        ]
    )
    return jnp.nanmedian(stack, axis=0)


def lenslet_status(
    light: Float[ArrayLike, "n_t n_s"], inside: Bool[ArrayLike, "n_t n_s"], lit_level
) -> Int[ArrayLike, "n_t n_s"]:
    """Status codes: ``edge`` (microimage off the sensor: ``~inside``), ``dark`` (neighbourhood
    median below ``lit_level``, counts), ``missing`` / ``dim`` (light below 25 % / 75 % of the
    neighbourhood median), ``dark`` (below ``lit_level`` although the neighbourhood is lit),
    else ``ok``."""
    env = local_median(light, inside)
    code = jnp.full(light.shape, STATUS.index("ok"), jnp.int8)
    code = jnp.where(light < lit_level, jnp.int8(STATUS.index("dark")), code)
    code = jnp.where(light < DIM * env, jnp.int8(STATUS.index("dim")), code)
    code = jnp.where(light < MISSING * env, jnp.int8(STATUS.index("missing")), code)
    code = jnp.where(~(env >= lit_level), jnp.int8(STATUS.index("dark")), code)
    return jnp.where(inside, code, jnp.int8(STATUS.index("edge")))
