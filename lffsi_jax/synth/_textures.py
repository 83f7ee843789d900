"""Analytic, resolution-free surface textures: random speckle dots and calibration dot grids.

Textures are evaluated at surface coordinates (ξ, η) in mm, so they need no stored
raster and are differentiable in position. Dots have a soft (logistic) edge of width
``edge`` mm, like printed dots.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from lffsi_jax.optics._sampling import hash_uniform as _hash_uniform


def _soft_disc(r, radius, edge):
    return jax.nn.sigmoid((radius - r) / edge)


class SpeckleTexture(eqx.Module):
    """Random round dots: at most one per square cell, random position, diameter and presence.

    Attributes:
        cell: cell size, mm (sets the dot density).
        d_min, d_max: dot diameter range, mm (the paper: 5–9 microlenses in object space).
        fill: probability that a cell holds a dot.
        background, foreground: radiance of the plate and of the dots.
        edge: edge softness, mm.
        seed: pattern seed (static: a different seed is a different pattern).
    """

    cell: Float[ArrayLike, ""]
    d_min: Float[ArrayLike, ""]
    d_max: Float[ArrayLike, ""]
    fill: Float[ArrayLike, ""]
    background: Float[ArrayLike, ""]
    foreground: Float[ArrayLike, ""]
    edge: Float[ArrayLike, ""]
    seed: int = eqx.field(static=True)

    def __init__(
        self,
        d_min,
        d_max,
        *,
        cell=None,
        fill=0.7,
        background=0.1,
        foreground=1.0,
        edge=0.02,
        seed=0,
    ):
        f = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
        self.d_min, self.d_max = f(d_min), f(d_max)
        self.cell = f(1.25 * d_max if cell is None else cell)
        self.fill, self.background, self.foreground, self.edge = (
            f(fill),
            f(background),
            f(foreground),
            f(edge),
        )
        self.seed = int(seed)

    def value_xy(self, xi, eta):
        """Radiance at surface coordinates (xi, eta), mm (elementwise)."""
        bi = jnp.floor(xi / self.cell).astype(jnp.int32)
        bj = jnp.floor(eta / self.cell).astype(jnp.int32)
        cover = jnp.zeros(jnp.shape(xi), dtype=self.cell.dtype)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                i, j = bi + di, bj + dj
                cx = (i + _hash_uniform(i, j, self.seed, 1)) * self.cell
                cy = (j + _hash_uniform(i, j, self.seed, 2)) * self.cell
                diam = self.d_min + (self.d_max - self.d_min) * _hash_uniform(i, j, self.seed, 3)
                present = _hash_uniform(i, j, self.seed, 4) < self.fill
                r = jnp.sqrt((xi - cx) ** 2 + (eta - cy) ** 2 + 1e-12)
                cover = jnp.maximum(
                    cover, jnp.where(present, _soft_disc(r, 0.5 * diam, self.edge), 0.0)
                )
        return self.background + (self.foreground - self.background) * cover

    def __call__(self, xi: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "..."]:
        return self.value_xy(xi[..., 0], xi[..., 1])


class DotGridTexture(eqx.Module):
    """Calibration target: dots of ``diameter`` on a square grid of ``pitch`` (mm), a dot at the
    origin.

    Variants (the defaults leave the classic infinite, complete, axis-aligned grid): the grid
    turned by ``rotation`` (rad) in the target plane; only the dots of nodes (i, j) with
    max(|i|, |j|)·pitch ≤ ``half_size`` (mm); a fraction ``missing`` of the nodes other than
    the origin left empty (drawn per node from ``seed``). Dark dots: swap ``background`` and
    ``foreground``.
    """

    pitch: Float[ArrayLike, ""]
    diameter: Float[ArrayLike, ""]
    background: Float[ArrayLike, ""]
    foreground: Float[ArrayLike, ""]
    edge: Float[ArrayLike, ""]
    rotation: Float[ArrayLike, ""]
    half_size: Float[ArrayLike, ""]
    missing: Float[ArrayLike, ""]
    seed: int = eqx.field(static=True)

    def __init__(
        self,
        pitch=1.0,
        diameter=0.45,
        *,
        background=0.05,
        foreground=1.0,
        edge=0.01,
        rotation=0.0,
        half_size=jnp.inf,
        missing=0.0,
        seed=0,
    ):
        f = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
        self.pitch, self.diameter = f(pitch), f(diameter)
        self.background, self.foreground, self.edge = f(background), f(foreground), f(edge)
        self.rotation, self.half_size, self.missing = f(rotation), f(half_size), f(missing)
        self.seed = int(seed)

    def value_xy(self, xi, eta):
        """Radiance at surface coordinates (xi, eta), mm (elementwise)."""
        c, s = jnp.cos(self.rotation), jnp.sin(self.rotation)  # exactly 1, 0 at rotation 0
        a, b = c * xi + s * eta, c * eta - s * xi
        i, j = jnp.round(a / self.pitch), jnp.round(b / self.pitch)
        r = jnp.sqrt((a - i * self.pitch) ** 2 + (b - j * self.pitch) ** 2 + 1e-12)
        ii, jj = i.astype(jnp.int32), j.astype(jnp.int32)
        kept = _hash_uniform(ii, jj, self.seed, 5) >= self.missing
        present = ((ii == 0) & (jj == 0)) | kept
        present &= jnp.maximum(jnp.abs(i), jnp.abs(j)) * self.pitch <= self.half_size
        disc = jnp.where(present, _soft_disc(r, 0.5 * self.diameter, self.edge), 0.0)
        return self.background + (self.foreground - self.background) * disc

    def __call__(self, xi: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "..."]:
        return self.value_xy(xi[..., 0], xi[..., 1])


class UniformTexture(eqx.Module):
    """Constant radiance (white/flat-field target)."""

    value: Float[ArrayLike, ""]

    def __init__(self, value=1.0):
        self.value = jnp.asarray(value, dtype=float)

    def value_xy(self, xi, eta):
        return jnp.broadcast_to(self.value, jnp.shape(xi)).astype(self.value.dtype)

    def __call__(self, xi: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "..."]:
        return jnp.broadcast_to(self.value, xi.shape[:-1])
