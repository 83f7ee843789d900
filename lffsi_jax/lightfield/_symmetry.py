"""Per-lenslet microimage centres by point symmetry, each in its own cell.

A microimage (a lit disc, a rounded square: any point-symmetric shape) is symmetric about its
centre c: I(c + x) = I(c − x). Its centre is where the symmetric difference

    E(c) = Σ_x w(x) [I(c + x) − I(c − x)]²,   w: anti-aliased disc of radius ``radius``

is least, found by Gauss–Newton steps from the lattice-model centre (bilinear samples; the
image gradient by central differences). The window is the lenslet's own cell (radius half a
pitch), so its neighbours, whose jitter is independent, hardly enter: on a synthetic jittered
array (σ 0.03 pitch) the measured displacement follows the true one with slope 1.07 and
correlation 0.99, where the lattice fit's lock-in window (two pitches, so the mean of a lenslet
and its neighbours) gave slope 0.50 (``benchmarks/RESULTS.md``, "Lenslet grid on real sensors").
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike
from lffsi_jax.lightfield._sample import bilinear

_MAX_SHIFT = 0.25  # a refined centre stays within this many pitches (2·radius) of its start


_MAX_TAPS = 10  # window taps per radius: larger microimages are sampled every ``step`` px


def _offsets(half: int, step: int):
    k = jnp.arange(-half, half + 1) * step
    oy, ox = jnp.meshgrid(k, k, indexing="ij")
    return jnp.stack([ox.reshape(-1), oy.reshape(-1)], axis=-1).astype(jnp.float32)


def _refine_one(img, gx, gy, c0, off, w, max_shift, iters):
    """Gauss–Newton minimisation of E for one lenslet from ``c0`` (2,), px."""

    def step(_, c):
        p, m = c[None] + off, c[None] - off
        r = (bilinear(img, p) - bilinear(img, m)) * w
        jac = jnp.stack([bilinear(gx, p) - bilinear(gx, m), bilinear(gy, p) - bilinear(gy, m)], -1)
        jac = jac * w[:, None]
        a = jac.T @ jac
        a = a + (1e-6 * jnp.trace(a) + 1e-20) * jnp.eye(2)
        d = jnp.clip(jnp.linalg.solve(a, jac.T @ r), -1.0, 1.0)  # ≤ 1 px per step
        c = c - d
        return c0 + jnp.clip(c - c0, -max_shift, max_shift)

    return jax.lax.fori_loop(0, iters, step, c0)


@partial(jax.jit, static_argnames=("half", "step", "iters"))
def _symmetry_kernel(img, centres, radius, *, half, step, iters):
    gy, gx = jnp.gradient(img)
    off = _offsets(half, step)
    w = jnp.clip((radius - jnp.linalg.norm(off, axis=-1)) / step + 0.5, 0.0, 1.0)
    max_shift = _MAX_SHIFT * 2.0 * radius
    row = jax.vmap(lambda c: _refine_one(img, gx, gy, c, off, w, max_shift, iters))
    return jax.lax.map(row, centres)  # one lenslet row at a time bounds the memory


def symmetry_centres(
    img: Float[ArrayLike, "H W"],
    centres: Float[ArrayLike, "n_t n_s 2"],
    radius: FloatLike,
    *,
    iters: int = 6,
) -> Float[ArrayLike, "n_t n_s 2"]:
    """Point-symmetry centre of every microimage, started from ``centres`` (column, row), px.

    Args:
        img: dark-subtracted, despeckled white image.
        centres: starting centres (the lattice model), px.
        radius: window radius, px (half the pitch: the lenslet's own cell; traced). Sampled
            every pixel up to 10 px, every ⌈radius/10⌉ px beyond (bilinear).
        iters: Gauss–Newton steps (static; 6 converge from ≤ 1 px off).

    Returns:
        refined centres, each within ``0.5·radius`` of its start, px. Meaningful only where
        the microimage is lit and whole (``LensletGrid.status`` ``ok``).
    """
    step = max(1, math.ceil(float(radius) / _MAX_TAPS))
    half = math.ceil(float(radius) / step) + 1
    return _symmetry_kernel(
        jnp.asarray(img, jnp.float32),
        jnp.asarray(centres, jnp.float32),
        jnp.float32(radius),
        half=half,
        step=step,
        iters=int(iters),
    )
