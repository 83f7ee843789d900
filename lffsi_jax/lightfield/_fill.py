"""Filling the view samples of unlit lenslets from their neighbours.

A missing (or dusty, unlit) lenslet is dark at the same lenslet in every perspective view: a
fixed feature that pulls the disparity correlation of every window containing it towards zero
shift. Its samples are replaced, view by view, by the mean of the good samples among its 3×3
lenslet neighbours, grown inwards ring by ring (``_RINGS`` passes) for clusters.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Bool, Float

_RINGS = 3  # fill passes: clusters up to 2·_RINGS lenslets across are filled


def _neighbour_sum(x: Float[ArrayLike, "k n_t n_s"]) -> Float[ArrayLike, "k n_t n_s"]:
    """Sum over the 3×3 lenslet neighbourhood (zero outside the array)."""
    n_t, n_s = x.shape[1:]
    p = jnp.pad(x, ((0, 0), (1, 1), (1, 1)))
    return sum(p[:, i : i + n_t, j : j + n_s] for i in range(3) for j in range(3))


def fill_lenslets(
    views: Float[ArrayLike, "k n_t n_s"], bad: Bool[ArrayLike, "k n_t n_s"]
) -> Float[ArrayLike, "k n_t n_s"]:
    """``views`` with the ``bad`` samples replaced by the mean of their good 3×3 neighbours,
    repeated ``_RINGS`` times so filled samples feed the next ring; samples with no good
    neighbour within ``_RINGS`` lenslets keep their value."""
    good = ~bad

    def ring(_, carry):
        v, g = carry
        gf = g.astype(v.dtype)
        n = _neighbour_sum(gf)
        mean = _neighbour_sum(v * gf) / jnp.maximum(n, 1.0)
        new = ~g & (n > 0)
        return jnp.where(new, mean, v), g | new

    out, _ = jax.lax.fori_loop(0, _RINGS, ring, (views, good))
    return out
