"""Normalised median test (Westerweel & Scarano 2005) of the track velocities of one frame
pair: each point's velocity against the median of its ``NEIGHBOURS`` nearest points of the same
pair, per component, in units of their median absolute deviation from that median plus a noise
level ε. A track whose fitted depth drifts (a neighbour's light sliding through its fit) gives
a w that no test along its own track sees but that its spatial neighbours contradict."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from lffsi_jax._types import NumArray

NEIGHBOURS = 8  # nearest points of the same pair that a point is tested against


def median_outliers(
    position: NumArray,
    velocity: NumArray,
    threshold: float,
    eps: NumArray | float = 0.0,
    neighbours: int = NEIGHBOURS,
) -> np.ndarray:
    """Mask of the points failing the normalised median test.

    Args:
        position: (n_tracks, n_pairs, 3) mm, NaN where absent (``Tracks.pair_points``).
        velocity: (n_tracks, n_pairs, 3) mm/frame, NaN where absent.
        threshold: a point fails when ``|v − med| / (r_med + ε)`` exceeds this on some
            component (2: the test's usual level); ≤ 0: no point fails.
        eps: the noise level ε (3,) or one value, mm/frame (e.g. the median 1σ of the
            velocities), which keeps a smooth, precise field from failing on its own gradient.
        neighbours: nearest points of the same pair in the median (a pair with no more points
            than this is not tested).

    Returns:
        (n_tracks, n_pairs) bool, True: the point fails.
    """
    pos, vel = np.asarray(position, float), np.asarray(velocity, float)
    bad = np.zeros(pos.shape[:2], bool)
    if threshold <= 0:
        return bad
    eps = np.broadcast_to(np.asarray(eps, float), (3,))
    for p in range(pos.shape[1]):
        idx = np.flatnonzero(np.all(np.isfinite(pos[:, p]) & np.isfinite(vel[:, p]), axis=-1))
        if len(idx) <= neighbours:
            continue
        v = vel[idx, p]
        _, nn = cKDTree(pos[idx, p]).query(pos[idx, p], k=neighbours + 1)
        near = v[nn[:, 1:]]  # (m, neighbours, 3), the point itself left out
        med = np.median(near, axis=1)
        spread = np.median(np.abs(near - med[:, None]), axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            r = np.abs(v - med) / (spread + eps)
        bad[idx, p] = np.any(r > threshold, axis=1)
    return bad
