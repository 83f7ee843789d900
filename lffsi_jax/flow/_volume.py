"""The reconstruction volume: a regular grid of cubic voxels in the world frame (mm)."""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike


class VolumeGrid(eqx.Module):
    """Cubic voxels; arrays on the grid are ``(nz, ny, nx)`` (axis order z, y, x).

    Attributes:
        origin: centre of voxel ``[0, 0, 0]`` as (x, y, z), mm.
        voxel: voxel edge length, mm.
        shape: ``(nz, ny, nx)`` (static).
    """

    origin: Float[ArrayLike, "3"]
    voxel: Float[ArrayLike, ""]
    shape: tuple[int, int, int] = eqx.field(static=True)

    def __init__(self, origin, voxel, shape):
        shape = tuple(int(n) for n in shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(f"shape must be three positive ints (nz, ny, nx), got {shape}")
        if not float(voxel) > 0:
            raise ValueError(f"voxel size must be positive (mm), got {voxel}")
        self.origin = jnp.asarray(origin, dtype=jnp.float32).reshape(3)
        self.voxel = jnp.asarray(voxel, dtype=jnp.float32)
        self.shape = shape

    @classmethod
    def from_bounds(cls, bounds, voxel: FloatLike) -> VolumeGrid:
        """Grid covering ``bounds = (x0, x1, y0, y1, z0, z1)`` (mm) with voxels of ``voxel`` mm;
        the voxel count per axis is ``round((hi - lo) / voxel)`` and the grid is centred."""
        b = np.asarray(bounds, dtype=float).reshape(3, 2)
        if np.any(b[:, 1] <= b[:, 0]):
            raise ValueError(
                f"volume bounds must be (x0, x1, y0, y1, z0, z1) with x0 < x1 etc., got {bounds}"
            )
        n = [max(1, round((hi - lo) / voxel)) for lo, hi in b]
        centre = b.mean(axis=1)
        origin = centre - 0.5 * (np.asarray(n) - 1) * voxel
        return cls(origin, voxel, (n[2], n[1], n[0]))

    @property
    def n_voxels(self) -> int:
        return math.prod(self.shape)

    def axis(self, k: int) -> Float[ArrayLike, " n"]:
        """Voxel-centre coordinates along world axis ``k`` (0 = x, 1 = y, 2 = z), mm."""
        n = self.shape[2 - k]
        return self.origin[k] + self.voxel * jnp.arange(n, dtype=jnp.float32)

    def bounds(self) -> Float[ArrayLike, "3 2"]:
        """Outer faces of the grid, ``[[x0, x1], [y0, y1], [z0, z1]]``, mm."""
        n = jnp.asarray(self.shape[::-1], dtype=jnp.float32)
        lo = self.origin - 0.5 * self.voxel
        return jnp.stack([lo, lo + n * self.voxel], axis=1)

    def _bc(self, a, p):
        return a.reshape((1,) * (p.ndim - 1) + (3,))

    def index_to_world(self, ijk: Float[ArrayLike, "... 3"]) -> Float[ArrayLike, "... 3"]:
        """Fractional voxel index (i=x, j=y, l=z) → world (x, y, z), mm."""
        ijk = jnp.asarray(ijk, jnp.float32)
        return self._bc(self.origin, ijk) + self.voxel * ijk

    def world_to_index(self, xyz: Float[ArrayLike, "... 3"]) -> Float[ArrayLike, "... 3"]:
        """World (x, y, z), mm → fractional voxel index (i=x, j=y, l=z)."""
        xyz = jnp.asarray(xyz, jnp.float32)
        return (xyz - self._bc(self.origin, xyz)) / self.voxel

    def centres(self) -> Float[ArrayLike, "nz ny nx 3"]:
        """World coordinates (x, y, z) of every voxel centre, mm."""
        z, y, x = jnp.meshgrid(self.axis(2), self.axis(1), self.axis(0), indexing="ij")
        return jnp.stack([x, y, z], axis=-1)
