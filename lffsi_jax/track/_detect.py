"""Particle candidates from a MART volume: 3D local maxima above a threshold, at least a
minimum separation apart, refined to sub-voxel precision by a three-point Gaussian fit per
axis, in world coordinates (mm)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import NumArray
from lffsi_jax.flow import VolumeGrid
from lffsi_jax.track._settings import LocateSettings

_TINY = 1e-30  # floor under logarithms of the Gaussian peak fit


@eqx.filter_jit
def _peaks(volume, threshold, m: int):
    """Maxima mask ``(nz, ny, nx)``: equal to the maximum of its ``(2m + 1)³`` neighbourhood
    (outside the volume: −∞) and above ``threshold`` × the volume's maximum."""
    w = 2 * m + 1
    mx = lax.reduce_window(volume, -jnp.inf, lax.max, (w, w, w), (1, 1, 1), "SAME")
    return (volume >= mx) & (volume > threshold * jnp.max(volume))


def _gauss3(lo, c, hi):
    """Sub-voxel offset in (−½, ½) of the peak of a Gaussian through three samples."""
    a, b, d = (np.log(np.maximum(v, _TINY)) for v in (lo, c, hi))
    den = a - 2 * b + d
    off = np.where(den < 0, 0.5 * (a - d) / np.where(den < 0, den, -1.0), 0.0)
    return np.clip(off, -0.5, 0.5)


def subvoxel_peaks(volume: NumArray, idx: NumArray) -> np.ndarray:
    """Fractional voxel indices ``(N, 3)`` as (i=x, j=y, l=z) of the maxima at integer
    ``idx (N, 3)`` (l, j, i): a three-point Gaussian fit along each axis (no shift at faces)."""
    v = np.asarray(volume, np.float64)
    out = idx.astype(np.float64)
    for ax in range(3):
        n = v.shape[ax]
        inner = (idx[:, ax] > 0) & (idx[:, ax] < n - 1)
        lo, hi = idx.copy(), idx.copy()
        lo[:, ax] = np.maximum(idx[:, ax] - 1, 0)
        hi[:, ax] = np.minimum(idx[:, ax] + 1, n - 1)
        off = _gauss3(v[tuple(lo.T)], v[tuple(idx.T)], v[tuple(hi.T)])
        out[:, ax] += np.where(inner, off, 0.0)
    return out[:, ::-1]


def _suppress(idx: NumArray, shape, m: int) -> np.ndarray:
    """Greedy non-maximum suppression of maxima ``idx (N, 3)`` sorted brightest first: keep
    one unless a kept one lies within ``m`` voxels per axis (equal maxima of a plateau)."""
    taken = np.zeros(shape, bool)
    keep = []
    for n, (a, b, c) in enumerate(idx):
        if not taken[a, b, c]:
            keep.append(n)
            taken[
                max(a - m, 0) : a + m + 1, max(b - m, 0) : b + m + 1, max(c - m, 0) : c + m + 1
            ] = True
    return idx[np.asarray(keep, int)]


def detect_particles(
    volume: Float[ArrayLike, "nz ny nx"], grid: VolumeGrid, settings: LocateSettings
) -> np.ndarray:
    """Candidate particle positions ``(N, 3)`` (x, y, z) mm, brightest first: the local maxima
    of ``volume`` above ``settings.threshold`` × its maximum, at least
    ``settings.min_separation_vox`` voxels apart along some axis (of equal maxima closer than
    that, such as a flat top, the first in raster order is kept), each refined by a three-point
    Gaussian fit per axis.

    Raises ValueError for a volume whose shape differs from ``grid.shape`` or that holds NaN /
    inf or nothing above zero."""
    v = np.asarray(volume, np.float32)
    if v.shape != grid.shape:
        raise ValueError(
            f"detect_particles: volume shape {v.shape} does not match the grid's {grid.shape} "
            "(nz, ny, nx); pass the grid the volume was reconstructed on"
        )
    if not np.all(np.isfinite(v)):
        raise ValueError("detect_particles: the volume holds NaN or inf values")
    if not v.max() > 0:
        raise ValueError("detect_particles: the volume is empty (nothing above 0)")
    m = settings.min_separation_vox
    idx = np.argwhere(np.asarray(_peaks(jnp.asarray(v), settings.threshold, m)))
    idx = _suppress(idx[np.argsort(-v[tuple(idx.T)], kind="stable")], v.shape, m)
    ijk = subvoxel_peaks(v, idx)
    return np.asarray(grid.index_to_world(jnp.asarray(ijk, jnp.float32)), np.float32)
