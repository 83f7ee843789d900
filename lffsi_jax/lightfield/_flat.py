"""Per-pixel flat-fielding for view sampling: the white's pixel gain and bad pixels.

Dividing sampled views by the sampled white (a ratio of kernel-weighted sums) cancels a gain
that is smooth over the sampling footprint, but not a per-pixel gain pattern (PRNU): the view
sample then weights each pixel of a textured microimage by its gain. Here each lit pixel of
the frame is divided by the white (dark subtracted) first — exact for any gain pattern — and a
view sample is the kernel-weighted mean of the good pixels of its footprint. Bad pixels —
dead or stuck (white − dark ≈ 0) or far brighter than their neighbours, inside the lit
microimages — and unlit pixels (white below 5 % of its mean) get weight 0.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import ArrayLike, Bool, Float

from lffsi_jax.lightfield._sample import median3x3

BAD_LOW = 0.2  # white / its 3×3 median below this inside lit microimages: bad (dead, stuck)
BAD_HIGH = 3.0  # … above this: bad (hot in the white)
LIT = 0.05  # pixels below this fraction of the white's mean: unlit
_INTERIOR = 0.25  # microimage interior: 3×3 median above this fraction of its maximum


def bad_pixels(white: Float[ArrayLike, "H W"]) -> Bool[ArrayLike, "H W"]:
    """Bad-pixel map of a dark-subtracted white (H, W): pixels of the microimages' interiors
    (3×3 median ≥ ¼ of its maximum) below 0.2× or above 3× that median."""
    m = median3x3(white)
    inner = m >= _INTERIOR * jnp.max(m)
    return inner & ((white < BAD_LOW * m) | (white > BAD_HIGH * m))


def flat_field(
    white: Float[ArrayLike, "H W"],
) -> tuple[Float[ArrayLike, "H W"], Float[ArrayLike, "H W"]]:
    """(correction, weight), both (H, W): a frame ``f`` (dark subtracted) flat-fielded per pixel
    is ``f · correction`` (= level / white, in counts of the white's mean lit level; 0 at bad and
    unlit pixels), and its view samples are ``sample(f · correction) / sample(weight)`` with
    ``weight`` 1 at the good lit pixels, 0 elsewhere."""
    good = (white >= LIT * jnp.mean(white)) & ~bad_pixels(white)
    level = jnp.sum(jnp.where(good, white, 0.0)) / jnp.maximum(jnp.sum(good), 1)
    correction = jnp.where(good, level / jnp.maximum(white, 1e-12), 0.0)
    return correction, good.astype(white.dtype)
