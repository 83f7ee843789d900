"""PIV-guided bins: the MART + PIV field carries each track point's velocity to its bin centre.

A bin's value is read at its centre ``c``, but its points sit elsewhere in the cell; where the
tracks are sparse (one point per bin is the rule at the paper's seeding) the field between a
point and ``c`` is the bin's error, not the track (RESULTS.md, "Depth velocity at 16 frames").
Guided, the bins take the residuals ``r = v − g(p)`` of the points against the PIV field ``g``
(trilinear at the point), bin them with the chosen statistic and add ``g(c)`` back:
``value = g(c) + bin(r)``. Where ``g``'s error varies slowly over a bin (the window-smoothing of
a correlation), the residual is smooth and the transfer from ``p`` to ``c`` is exact; the tracks
still set the value (a ``g`` off by any linear field gives the same bins). A component PIV does
not resolve (w of a single-camera light field: its slope against the truth is near 0) carries
its own error into ``r`` and is left unguided: ``"uv"``, the default.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import RegularGridInterpolator
from scipy.ndimage import distance_transform_edt

from lffsi_jax._types import NumArray

GUIDES = ("none", "uv", "uvw")


def guide_mask(guide: str) -> np.ndarray:
    """(3,) bool: the components (u, v, w) a ``guide`` name guides."""
    if guide not in GUIDES:
        raise ValueError(f"bin guide must be one of {GUIDES}, got {guide!r}")
    return np.array([c in guide for c in "uvw"]) if guide != "none" else np.zeros(3, bool)


def guide_field(field, n_pairs: int, shape: tuple[int, int, int]) -> np.ndarray:
    """The guide as (n_pairs, nz, ny, nx, 3) mm/frame, non-finite vectors filled by the nearest
    finite one of the same pair and component.

    Args:
        field: a ``flow.FlowSeries`` (its ``fields``, one per frame pair), a sequence of
            ``VectorField``, one ``VectorField`` (every pair alike), or an array
            (n_pairs, nz, ny, nx, 3) on the bins' grid.
        n_pairs, shape: the bins' pairs and grid (nz, ny, nx).
    """
    fields = getattr(field, "fields", field)
    if hasattr(fields, "velocity"):
        fields = [fields] * n_pairs
    try:
        g = np.stack([np.asarray(f.velocity, float) for f in fields])
    except (AttributeError, TypeError):
        g = np.asarray(fields, float)
    if g.shape != (n_pairs, *shape, 3):
        raise ValueError(
            f"the bin guide has shape {g.shape}, the bins (n_pairs, nz, ny, nx, 3) = "
            f"{(n_pairs, *shape, 3)}: guide with the MART + PIV field of the same frames and grid"
        )
    bad = ~np.isfinite(g)
    if bad.all(axis=(1, 2, 3)).any():
        raise ValueError("the bin guide has a frame pair without one finite vector")
    if bad.any():
        g = g.copy()
        for p, c in zip(*np.nonzero(bad.any(axis=(1, 2, 3))), strict=True):
            idx = distance_transform_edt(
                bad[p, ..., c], return_distances=False, return_indices=True
            )
            g[p, ..., c] = g[p, ..., c][tuple(idx)]
    return g


def guide_at(g: NumArray, axes, pair: NumArray, position: NumArray) -> np.ndarray:
    """The guide ``g`` (n_pairs, nz, ny, nx, 3) trilinear at ``position`` (m, 3) mm (x, y, z) of
    frame pairs ``pair`` (m,); beyond the outer vectors (the outer cells reach the volume's
    faces) extrapolated linearly, as the residual's own linear model is. ``axes``: the grid's
    (x, y, z) centres, mm."""
    zyx = tuple(np.asarray(a, float) for a in (axes[2], axes[1], axes[0]))
    q = np.asarray(position, float)[:, ::-1]
    out = np.empty((len(q), 3))
    # an axis of one centre: the value there, constant across the cell
    keep = [a.size > 1 for a in zyx]
    sub = tuple(a for a, k in zip(zyx, keep, strict=True) if k)
    for p in np.unique(pair):
        m = pair == p
        vals = g[p][tuple(slice(None) if k else 0 for k in keep)]
        if not sub:
            out[m] = vals
            continue
        interp = RegularGridInterpolator(sub, vals, bounds_error=False, fill_value=None)
        out[m] = interp(q[m][:, keep])
    return out
