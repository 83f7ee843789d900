"""The paper's "ideal solution": volumes of 3×3×3-voxel Gaussian particles at their true
positions, which separate the tomographic error (MART) from the correlation error (PIV)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike
from lffsi_jax.flow._volume import VolumeGrid

_OFFS = np.stack(np.meshgrid(*(np.arange(-1.0, 2.0, dtype=np.float32),) * 3, indexing="ij"), -1)
_OFFS = _OFFS.reshape(-1, 3)


def particle_volume(
    grid: VolumeGrid,
    positions: Float[ArrayLike, "n 3"],
    intensities: Float[ArrayLike, " n"] | None = None,
    *,
    sigma_vox: FloatLike = 0.6,
    chunk: int = 4096,
) -> Float[ArrayLike, "nz ny nx"]:
    """Volume ``(nz, ny, nx)`` with one Gaussian blob (σ = ``sigma_vox`` voxels, truncated to
    the 3×3×3 voxels around the nearest voxel, weights summing to the intensity) per particle
    at ``positions`` (x, y, z; mm). Particles outside the grid deposit only what falls inside.
    ``sigma_vox`` is traced (a new value does not recompile); ``chunk`` particles per scan step."""
    return _particle_volume(
        grid, positions, intensities, jnp.asarray(sigma_vox, jnp.float32), int(chunk)
    )


@eqx.filter_jit
def _particle_volume(grid: VolumeGrid, positions, intensities, sigma_vox, chunk: int):
    n = positions.shape[0]
    val = jnp.ones(n, jnp.float32) if intensities is None else jnp.asarray(intensities, jnp.float32)
    n_chunks = max(1, -(-n // chunk))
    pad = n_chunks * chunk - n
    idx = grid.world_to_index(jnp.asarray(positions, jnp.float32))[:, ::-1]  # (l, j, i)
    idx = jnp.pad(idx, ((0, pad), (0, 0))).reshape(n_chunks, chunk, 3)
    val = jnp.pad(val, (0, pad)).reshape(n_chunks, chunk)
    shape = jnp.asarray(grid.shape).reshape(1, 1, 3)

    def step(vol, xs):
        p, v = xs
        c = jnp.round(p)[:, None, :] + _OFFS[None]
        w = jnp.exp(-0.5 * jnp.sum((c - p[:, None, :]) ** 2, axis=-1) / sigma_vox**2)
        w = w / jnp.sum(w, axis=1, keepdims=True) * v[:, None]
        ci = c.astype(jnp.int32)
        inside = jnp.all((ci >= 0) & (ci < shape), axis=-1)
        flat = (ci[..., 0] * grid.shape[1] + ci[..., 1]) * grid.shape[2] + ci[..., 2]
        flat = jnp.where(inside, flat, grid.n_voxels)
        return vol.at[flat.ravel()].add(w.ravel(), mode="drop"), None

    vol, _ = lax.scan(step, jnp.zeros(grid.n_voxels, jnp.float32), (idx, val))
    return vol.reshape(grid.shape)
