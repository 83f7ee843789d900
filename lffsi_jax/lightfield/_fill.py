"""Filling the view samples of unlit lenslets from their neighbours.

A missing (or dusty, unlit) lenslet is dark at the same lenslet in every perspective view: a
fixed feature that pulls the disparity correlation of every window containing it towards zero
shift. Its samples are replaced, view by view, from the good samples among its 3×3 lenslet
neighbours, grown inwards ring by ring (``_RINGS`` passes) for clusters.

Each of the four lines through the sample (row, column, two diagonals) whose two opposite
neighbours are good predicts their mean; the predictions are averaged with weights
1 / (|a − b| + δ)², so the line along an edge (the smallest difference) dominates. The 3×3
mean this replaces blurs an edge across the hole: on the rim of a speckle it gave twice the
true value (481 against 230 counts at a missing lenslet of the robustness matrix's plate,
where the pair along the rim gives 261), a fixed bright spot that biased the point of the
window around it by 0.4 microlenses. A sample with no good opposite pair (inside a cluster)
takes the mean of its good neighbours. Both are exact on a linear field.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Bool, Float

_RINGS = 3  # fill passes: clusters up to 2·_RINGS lenslets across are filled
_LINES = ((0, 1), (1, 0), (1, 1), (1, -1))  # (dt, ds) of the row, column and diagonals
_DELTA = 0.05  # δ of the line weights, a fraction of the mean |a − b| of the sample's lines


def _shifted(x: Float[ArrayLike, "k n_t n_s"], dt: int, ds: int) -> Float[ArrayLike, "k n_t n_s"]:
    """``x[:, t + dt, s + ds]`` at every (t, s), 0 outside the array."""
    n_t, n_s = x.shape[1:]
    p = jnp.pad(x, ((0, 0), (1, 1), (1, 1)))
    return p[:, 1 + dt : 1 + dt + n_t, 1 + ds : 1 + ds + n_s]


def _neighbour_sum(x: Float[ArrayLike, "k n_t n_s"]) -> Float[ArrayLike, "k n_t n_s"]:
    """Sum over the 3×3 lenslet neighbourhood (zero outside the array)."""
    return sum(_shifted(x, i, j) for i in (-1, 0, 1) for j in (-1, 0, 1))


def _line_fill(v, gf):
    """(value, defined): the weighted mean of the complete lines' predictions at every sample."""
    pairs = []
    for dt, ds in _LINES:
        a, b = _shifted(v * gf, dt, ds), _shifted(v * gf, -dt, -ds)
        both = _shifted(gf, dt, ds) * _shifted(gf, -dt, -ds)
        pairs.append((0.5 * (a + b), jnp.abs(a - b), both))
    n = sum(p[2] for p in pairs)
    delta = _DELTA * sum(p[1] * p[2] for p in pairs) / jnp.maximum(n, 1.0) + 1e-12
    w = [p[2] / (p[1] + delta) ** 2 for p in pairs]
    value = sum(wi * p[0] for wi, p in zip(w, pairs, strict=True)) / jnp.maximum(sum(w), 1e-30)
    return value, n > 0


def fill_lenslets(
    views: Float[ArrayLike, "k n_t n_s"], bad: Bool[ArrayLike, "k n_t n_s"]
) -> Float[ArrayLike, "k n_t n_s"]:
    """``views`` with the ``bad`` samples filled from their good 3×3 neighbours (the lines
    along the smallest difference first, see the module doc, else the neighbours' mean),
    repeated ``_RINGS`` times so filled samples feed the next ring; samples with no good
    neighbour within ``_RINGS`` lenslets keep their value."""
    good = ~bad

    def ring(_, carry):
        v, g = carry
        gf = g.astype(v.dtype)
        n = _neighbour_sum(gf)
        mean = _neighbour_sum(v * gf) / jnp.maximum(n, 1.0)
        line, has_line = _line_fill(v, gf)
        new = ~g & (n > 0)
        return jnp.where(new, jnp.where(has_line, line, mean), v), g | new

    out, _ = jax.lax.fori_loop(0, _RINGS, ring, (views, good))
    return out
