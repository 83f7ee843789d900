"""Eulerian bins of track velocities on the PIV grid: per frame pair, the mean velocity of the
track points in each bin (the cell around a PIV vector) and their count."""

from __future__ import annotations

import equinox as eqx
import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.track._tracks import Tracks


class TrackBins(eqx.Module):
    """x (nx,), y (ny,), z (nz,): bin centres (the PIV vector positions), mm;
    velocity (n_pairs, nz, ny, nx, 3): mean (u, v, w) of the track points of the pair
    (t, t + 1) in each bin, mm/frame, NaN where empty; count (n_pairs, nz, ny, nx)."""

    x: NumArray
    y: NumArray
    z: NumArray
    velocity: NumArray
    count: NumArray

    def ensemble(self) -> tuple[np.ndarray, np.ndarray]:
        """Velocity (nz, ny, nx, 3) mm/frame and count (nz, ny, nx) over all pairs together."""
        c = self.count.sum(0)
        s = np.nansum(self.velocity * self.count[..., None], axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(c[..., None] > 0, s / c[..., None], np.nan), c


def bin_edges(centres: NumArray, span: tuple[float, float] | NumArray | None = None) -> np.ndarray:
    """(n + 1,) faces of the cells around sorted ``centres`` (n,): the midpoints, and half a
    spacing beyond the ends (a single centre: ±0.5 mm), or out to ``span = (lo, hi)`` mm where
    that lies farther (the volume the PIV windows cover)."""
    c = np.asarray(centres, float)
    if c.size == 1:
        e = np.array([c[0] - 0.5, c[0] + 0.5])
    else:
        if np.any(np.diff(c) <= 0):
            raise ValueError(f"bin centres must increase strictly, got {c}")
        mid = 0.5 * (c[1:] + c[:-1])
        e = np.concatenate([[2 * c[0] - mid[0]], mid, [2 * c[-1] - mid[-1]]])
    if span is not None:
        e[0], e[-1] = min(e[0], float(span[0])), max(e[-1], float(span[1]))
    return e


def _axes(grid):
    try:
        x, y, z = (np.asarray(a, float).ravel() for a in (grid.x, grid.y, grid.z))
    except AttributeError:
        if not (isinstance(grid, tuple) and len(grid) == 3):
            raise ValueError(
                "the bin grid must have x, y, z coordinates (mm): a flow.VectorField, "
                f"a Dataset of flow.nc, or a tuple (x, y, z); got {type(grid).__name__}"
            ) from None
        x, y, z = (np.asarray(a, float).ravel() for a in grid)
    return x, y, z


def bin_tracks(tracks: Tracks, grid, *, min_length: int = 2, bounds=None) -> TrackBins:
    """Mean track velocity per bin and frame pair on the PIV grid.

    Args:
        tracks: the tracks; each pair (t, t + 1) takes the points of the tracks present in both
            frames, at their fitted position and velocity half-way (``Tracks.pair_points``).
        grid: anything with x, y, z vector coordinates (mm): a ``flow.VectorField``, a
            ``flow.nc`` Dataset, or a tuple ``(x, y, z)``; the bins are the cells around them.
        min_length: only tracks at least this many frames long (shorter ones: likely ghosts).
        bounds: optional ``[[x0, x1], [y0, y1], [z0, z1]]`` mm, the volume: the outer cells
            reach its faces (a PIV vector stands for its whole window, which reaches them; the
            half spacing beyond the outer vectors alone leaves the volume's shell unbinned).

    Returns:
        :class:`TrackBins` (points outside the grid's cells are dropped).
    """
    x, y, z = _axes(grid)
    tr = tracks.select(min_length)
    pos, vel = tr.pair_points()  # (n, P, 3)
    n_pairs = tracks.n_frames - 1
    shape = (z.size, y.size, x.size)
    ok = np.all(np.isfinite(pos), -1) & np.all(np.isfinite(vel), -1)
    idx = []
    span = np.asarray(bounds, float).reshape(3, 2) if bounds is not None else [None] * 3
    for k, centres in enumerate((x, y, z)):
        e = bin_edges(centres, span[k])
        i = np.searchsorted(e, pos[..., k], side="right") - 1
        i = np.where(pos[..., k] == e[-1], e.size - 2, i)  # the last face belongs to the grid
        ok &= (i >= 0) & (i < centres.size)
        idx.append(i)
    pair = np.broadcast_to(np.arange(n_pairs), ok.shape)
    flat = np.ravel_multi_index((pair[ok], idx[2][ok], idx[1][ok], idx[0][ok]), (n_pairs, *shape))
    size = n_pairs * int(np.prod(shape))
    count = np.bincount(flat, minlength=size)
    sums = np.stack([np.bincount(flat, vel[ok][:, c], minlength=size) for c in range(3)], -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count[:, None] > 0, sums / count[:, None], np.nan)
    return TrackBins(
        x, y, z, mean.reshape(n_pairs, *shape, 3), count.reshape(n_pairs, *shape).astype(np.int32)
    )
