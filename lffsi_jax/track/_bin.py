"""Eulerian bins of track velocities on the PIV grid: per frame pair, the (weighted) mean or
median velocity of the track points in each bin (the cell around a PIV vector), or a local
linear fit of the points around its centre evaluated there (``_bin_linear.py``), their count,
and a gate on each track's quality."""

from __future__ import annotations

import equinox as eqx
import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.track._bin_guide import guide_at, guide_field, guide_mask
from lffsi_jax.track._bin_linear import cell_size, linear_bins
from lffsi_jax.track._bin_stats import (
    STATISTICS,
    WEIGHTS,
    mean_sigma,
    weighted_mean,
    weighted_median,
)
from lffsi_jax.track._consistency import quality
from lffsi_jax.track._median_test import median_outliers
from lffsi_jax.track._tracks import Tracks


class TrackBins(eqx.Module):
    """x (nx,), y (ny,), z (nz,): bin centres (the PIV vector positions), mm;
    velocity (n_pairs, nz, ny, nx, 3): the (weighted) mean, median or local linear fit (u, v,
    w) of the track points of the pair (t, t + 1) in each bin, mm/frame, NaN where empty; count
    (n_pairs, nz, ny, nx): the bin's own points; sigma: optional 1σ of each value (the same
    shape as velocity), propagated from the tracks' position uncertainty, mm/frame (None:
    tracks without one, or the median); support: optional (the linear fit's) points in each
    bin's fitted support (n_pairs, nz, ny, nx), 0 where the fit fell back to the support's
    weighted mean on some component (None: another statistic); guided: the components whose
    bins the PIV field guided (``"none"``, ``"uv"``, ``"uvw"``; ``_bin_guide.py``)."""

    x: NumArray
    y: NumArray
    z: NumArray
    velocity: NumArray
    count: NumArray
    sigma: NumArray | None = None
    support: NumArray | None = None
    guided: str = eqx.field(static=True, default="none")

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


def bin_tracks(
    tracks: Tracks,
    grid,
    *,
    min_length: int = 2,
    bounds=None,
    weights: str = "equal",
    statistic: str = "mean",
    max_chi2: float = 0.0,
    median_test: float = 0.0,
    guide=None,
    guided: str = "uv",
) -> TrackBins:
    """Track velocity per bin and frame pair on the PIV grid: the mean (or median) of its points.

    Args:
        tracks: the tracks; each pair (t, t + 1) takes the points of the tracks present in both
            frames, at their fitted position and velocity half-way (``Tracks.pair_points``).
        grid: anything with x, y, z vector coordinates (mm): a ``flow.VectorField``, a
            ``flow.nc`` Dataset, or a tuple ``(x, y, z)``; the bins are the cells around them.
        min_length: only tracks at least this many frames long (shorter ones: likely ghosts).
        bounds: optional ``[[x0, x1], [y0, y1], [z0, z1]]`` mm, the volume: the outer cells
            reach its faces (a PIV vector stands for its whole window, which reaches them; the
            half spacing beyond the outer vectors alone leaves the volume's shell unbinned).
        weights: ``"equal"`` (every point alike) or ``"inverse_variance"`` (each point by
            1 / the variance of its velocity, propagated from ``tracks.sigma`` through the
            track fit: ``Tracks.pair_variance``).
        statistic: ``"mean"``, ``"median"`` (weighted, robust to one wrong track among
            three or more) or ``"linear"``: the weighted least-squares fit ``a + G·(x − c)``
            per component of the pair's points around the bin centre ``c`` (tricube weights
            out to its 12 nearest points, 1.5–2 cells, × ``weights``), its value ``a`` at
            ``c``, in each occupied bin; the same support's weighted mean where it is too
            thin for a gradient (``_bin_linear.py``).
        max_chi2: track-quality gate: tracks whose reduced χ² against their own uncertainty
            (``track_chi2``, rescaled by its median over all tracks) exceeds this are left out;
            0: none (needs ``tracks.sigma``).
        median_test: normalised median test of each pair's points against their 8 nearest
            of the same pair (``_median_test.median_outliers``, ε the median 1σ of the pair
            velocities per component, 0 without ``tracks.sigma``): a point failing it on some
            component by more than this is not binned; 0: off. The test sees the points' own
            velocities, guided or not.
        guide: optional MART + PIV field of the same frame pairs on this grid (a
            ``flow.FlowSeries``, its ``VectorField`` list, or (n_pairs, nz, ny, nx, 3) mm/frame):
            the ``guided`` components bin the points' residuals against it (trilinear at each
            point) and add it back at the centre (``_bin_guide.py``); the 1σ stays the tracks'.
        guided: the components the guide guides: ``"uv"`` (PIV's resolved in-plane ones),
            ``"uvw"`` or ``"none"``.

    Returns:
        :class:`TrackBins` (points outside the grid's cells are dropped).
    """
    if weights not in WEIGHTS:
        raise ValueError(f"bin_tracks: weights must be one of {WEIGHTS}, got {weights!r}")
    if statistic not in STATISTICS:
        raise ValueError(f"bin_tracks: statistic must be one of {STATISTICS}, got {statistic!r}")
    if not max_chi2 >= 0:
        raise ValueError(f"bin_tracks: max_chi2 must be ≥ 0 (0: no gate), got {max_chi2}")
    if not median_test >= 0:
        raise ValueError(f"bin_tracks: median_test must be ≥ 0 (0: off), got {median_test}")
    mask = guide_mask(guided) if guide is not None else np.zeros(3, bool)
    x, y, z = _axes(grid)
    tr = tracks.select(min_length)
    if max_chi2 > 0:
        tr = tr.subset(~(quality(tr) > max_chi2))  # tracks without redundancy stay
    pos, vel = tr.pair_points()  # (n, P, 3)
    var = tr.pair_variance() if (weights != "equal" or tr.sigma is not None) else None
    n_pairs = tracks.n_frames - 1
    shape = (z.size, y.size, x.size)
    ok = np.all(np.isfinite(pos), -1) & np.all(np.isfinite(vel), -1)
    if weights != "equal":
        ok &= np.all(np.isfinite(var) & (var > 0), -1)
    if median_test > 0:
        eps = 0.0
        if var is not None and np.isfinite(var).any():
            eps = np.nan_to_num(np.nanmedian(np.sqrt(var), axis=(0, 1)))
        ok &= ~median_outliers(pos, vel, median_test, eps)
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
    g = guide_field(guide, n_pairs, shape) if mask.any() else None
    v = vel[ok]
    if g is not None:  # the residuals against the guide, where it guides
        v = v - mask * guide_at(g, (x, y, z), pair[ok], pos[ok])
    w = np.ones_like(v) if weights == "equal" else 1.0 / var[ok]
    sigma = support = None
    if statistic == "median":
        value = weighted_median(flat, v, w, size)
    else:
        value, sigma = weighted_mean(flat, v, w, size)
        if weights == "equal":
            sigma = None if var is None else mean_sigma(flat, var[ok], size)
    if statistic == "linear":
        value, sigma, support = _linear(
            pos[ok],
            v,
            w,
            None if var is None else var[ok],
            pair[ok],
            count,
            value,
            sigma,
            (n_pairs, *shape),
            (x, y, z),
        )
        support = support.reshape(n_pairs, *shape)
    if g is not None:
        value = value + mask * g.reshape(-1, 3)
    if sigma is not None:
        sigma = sigma.reshape(n_pairs, *shape, 3)
    return TrackBins(
        x,
        y,
        z,
        value.reshape(n_pairs, *shape, 3),
        count.reshape(n_pairs, *shape).astype(np.int32),
        sigma,
        support,
        "".join(c for c, m in zip("uvw", mask, strict=True) if m) or "none",
    )


def _linear(pos, vel, w, var, pair, count, mean, mean_sig, shape, axes):
    """The ``"linear"`` statistic at the occupied bins, their own ``mean`` (size, 3) (and its
    1σ ``mean_sig``) where not even the support's weighted mean is defined; also the support
    count (size,) int32."""
    occ = np.flatnonzero(count > 0)
    p, iz, iy, ix = np.unravel_index(occ, shape)
    centres = np.stack([axes[0][ix], axes[1][iy], axes[2][iz]], -1)
    spacing = np.array([cell_size(a) for a in axes])
    fit, fit_sig, n = linear_bins(pos, vel, w, var, pair, p, centres, spacing)
    value, ok = mean.copy(), np.isfinite(fit)
    value[occ] = np.where(ok, fit, mean[occ])
    support = np.zeros(count.size, np.int32)
    support[occ] = n  # 0 where some component fell back
    sigma = None
    if mean_sig is not None and fit_sig is not None:
        sigma = mean_sig.copy()
        sigma[occ] = np.where(ok, fit_sig, mean_sig[occ])
    return value, sigma, support
