"""Eulerian bins by a local linear fit ("polynomial binning": Agüí & Jiménez 1987, Kähler et al.
2012): per frame pair and occupied bin, the weighted least-squares fit ``u = a + G·(x − c)`` per
component of the pair's points around the bin centre ``c``, evaluated at ``c`` (= a). A bin's
plain mean carries the field's gradient × its points' offset from the centre; the fit removes it
(a linear field is recovered exactly), at the cost of the field's curvature over the support.

Support (LOESS-like, distances in cells: per axis the grid spacing): a tricube weight
``(1 − (d / R)³)³`` out to ``R`` = 1.1 × the distance of the ``NEIGHBOURS`` = 12th nearest point
of the pair (3 × the 4 parameters; the 1.1 gives the 12th a weight), at least ``SUPPORT`` = 1.5
cells (where tracks are dense: the bin and its face and edge neighbours, not the corners) and at
most ``MAX_SUPPORT`` = 2 cells: the span of the PIV's final window at its default 50 % overlap,
so that the bins resolve what the PIV vectors beside them resolve (a wider support lowers the
PTV bins' w error by averaging more points, at the cost of resolution and of u on the ring's
curved core; RESULTS.md, "Linear bins" and "The acceptance case").

A bin falls back to degree 0, per component, where its support is too thin for a gradient:
fewer than ``MIN_POINTS`` points, a weighted spread along some direction below ``MIN_SPREAD``
cells (points on a plane or a line), or ``c`` farther out of the support's cloud than the edge of
a uniform spread (the fit's variance inflation at ``c`` over the weighted mean's,
``1 + μᵀ Σ⁻¹ μ``, above ``MAX_INFLATION`` = 4; μ the cloud's weighted centroid off ``c``, Σ its
weighted covariance): there the fit extrapolates. Degree 0 is the same support's tricube-weighted
mean (LOESS lowering its degree where the design is singular), not the bin's own points alone:
where tracks are sparse most bins hold one point, whose velocity carries the field's gradient ×
its offset from ``c``, and the neighbours within the same support average that offset out
(RESULTS.md, "Depth velocity at 16 frames"). The caller keeps the bin's own mean only where even
that is undefined (an outer cell stretched to the volume's face can hold points beyond the
support)"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from lffsi_jax._types import NumArray

SUPPORT = 1.5  # least tricube radius, cells
NEIGHBOURS = 12  # the radius reaches this many nearest points of the pair ...
MAX_SUPPORT = 2.0  # ... but no farther than this, cells (the final PIV window at 50 % overlap)
MIN_POINTS = 6  # points of positive weight in a fitted support (4 parameters + 2)
MIN_SPREAD = 0.1  # cells: the support's weighted 1σ along its thinnest direction, at least
MAX_INFLATION = 4.0  # 1 + 3: c at the edge of a uniform 1D spread (its Mahalanobis² is 3)


def cell_size(centres: NumArray) -> float:
    """Grid spacing of sorted ``centres`` (n,), mm (median step; 1 mm for a single centre, the
    width of its cell in ``bin_edges``)."""
    c = np.asarray(centres, float)
    return float(np.median(np.diff(c))) if c.size > 1 else 1.0


def linear_bins(
    position: NumArray,
    velocity: NumArray,
    weight: NumArray,
    variance: NumArray | None,
    pair: NumArray,
    occupied: NumArray,
    centres: NumArray,
    spacing: NumArray,
    support: float = SUPPORT,
    neighbours: int = NEIGHBOURS,
    max_support: float = MAX_SUPPORT,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The local linear fit at each occupied bin centre.

    Args:
        position: (m, 3) mm, the binned pair points (x, y, z); velocity: (m, 3) mm/frame.
        weight: (m, 3) per-point weight of each component (1, or 1 / variance).
        variance: (m, 3) (mm/frame)² of each velocity, for the 1σ of the fit; None: no 1σ.
        pair: (m,) frame pair of each point.
        occupied: (k,) frame pair of each fitted bin; centres: (k, 3) its centre, mm.
        spacing: (3,) cell size per axis, mm (distances are measured in cells).
        support, neighbours, max_support: the tricube radius, cells: 1.1 × the distance of
            the ``neighbours``-th nearest point of the pair, clipped to [support, max_support]
            (``neighbours`` 0: ``support``).

    Returns:
        value (k, 3) mm/frame: the fit, or the support's weighted mean where the support cannot
        carry a gradient (NaN where it holds no point);
        sigma (k, 3) mm/frame, its 1σ propagated from ``variance`` (None without it);
        n (k,) points of positive weight in each bin's support, 0 where some component fell
        back to degree 0.
    """
    h = np.asarray(spacing, float)
    rows, cols, dist = [np.zeros(0, int)], [np.zeros(0, int)], [np.zeros(0)]
    k = len(centres)
    radius = np.full(k, float(support))
    for p in np.unique(occupied):
        bi, pi = np.flatnonzero(occupied == p), np.flatnonzero(pair == p)
        if pi.size == 0:
            continue
        tree = cKDTree(position[pi] / h)
        if neighbours > 0:
            dk, _ = tree.query(centres[bi] / h, k=[min(neighbours, pi.size)])
            radius[bi] = np.clip(1.1 * dk[:, 0], support, max_support)
        near = cKDTree(centres[bi] / h).sparse_distance_matrix(
            tree, float(radius[bi].max()), output_type="ndarray"
        )
        rows.append(bi[near["i"]])
        cols.append(pi[near["j"]])
        dist.append(near["v"])
    r, j, d = (np.concatenate(a) for a in (rows, cols, dist))
    kern = (1.0 - np.minimum(d / radius[r], 1.0) ** 3) ** 3
    r, j, kern = r[kern > 0], j[kern > 0], kern[kern > 0]
    x = np.concatenate([np.ones((r.size, 1)), (position[j] - centres[r]) / h], axis=1)
    q = 4  # a, G
    xx = (x[:, :, None] * x[:, None, :]).reshape(-1, q * q)
    w = kern[:, None] * weight[j]  # (links, 3)
    s = sp.csr_matrix((np.ones(r.size), (r, np.arange(r.size))), shape=(k, r.size))
    a = (s @ (w[:, :, None] * xx[:, None, :]).reshape(r.size, 3 * q * q)).reshape(k, 3, q, q)
    b = s @ (w[:, :, None] * velocity[j][:, :, None] * x[:, None, :]).reshape(-1, 3 * q)
    b = b.reshape(k, 3, q)
    n = np.bincount(r, minlength=k)
    good = _well_posed(a) & (n >= MIN_POINTS)[:, None]
    a_safe = np.where(good[..., None, None], a, np.eye(q))
    g = np.linalg.solve(a_safe, np.broadcast_to(np.eye(q)[0], (k, 3, q))[..., None])[..., 0]
    sw = a[..., 0, 0]  # (k, 3) the support's weight
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(sw > 0, b[..., 0] / sw, np.nan)  # degree 0: the weighted mean
    value = np.where(good, np.einsum("kci,kci->kc", g, b), mean)  # a = e₀ᵀ A⁻¹ b
    sigma = None
    if variance is not None:
        w2v = (w**2 * variance[j])[:, :, None] * xx[:, None, :]
        bv = (s @ w2v.reshape(r.size, 3 * q * q)).reshape(k, 3, q, q)
        var = np.einsum("kci,kcij,kcj->kc", g, bv, g)  # e₀ᵀ A⁻¹ B A⁻¹ e₀
        with np.errstate(invalid="ignore", divide="ignore"):
            var = np.where(good, var, bv[..., 0, 0] / sw**2)  # degree 0: Σ w² σ² / (Σ w)²
        sigma = np.where(np.isfinite(value), np.sqrt(np.maximum(var, 0.0)), np.nan)
    return value, sigma, np.where(good.all(1), n, 0)


def _well_posed(a: np.ndarray) -> np.ndarray:
    """(k, 3) bool: the normal matrices ``a (k, 3, 4, 4)`` (offsets in cells) come from a
    support spread at least ``MIN_SPREAD`` along every direction, with the centre within it."""
    sw = a[..., 0, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        mu = a[..., 0, 1:] / sw[..., None]
        cov = a[..., 1:, 1:] / sw[..., None, None] - mu[..., :, None] * mu[..., None, :]
    cov = np.where(np.isfinite(cov), cov, 0.0)
    spread = np.linalg.eigvalsh(cov)[..., 0] >= MIN_SPREAD**2
    cov = np.where(spread[..., None, None], cov, np.eye(cov.shape[-1]))
    mu = np.where(np.isfinite(mu), mu, 0.0)
    m2 = np.einsum("kci,kci->kc", mu, np.linalg.solve(cov, mu[..., None])[..., 0])
    return (sw > 0) & spread & (1.0 + m2 <= MAX_INFLATION)
