"""Outlier test of the point cloud on its window grid that is exact for planar surfaces.

The normalised median test of PIV (Westerweel & Scarano 2005) compares each value with the
median of its 8 neighbours. Under a gradient that median is biased wherever the neighbours
are not symmetric about the point (edges, corners, gaps, and points located at their
windows' information centroids, which are not on a regular grid): on an inclined plate it
flags good points by the dozen. Here each point's depth is compared with the least-squares
plane z = a + b (x − x₀) + c (y − y₀) through its valid neighbours in the surrounding 5×5
windows, normalised by the median absolute residual of those neighbours plus ``eps``, times
√(1 + h): h = [(AᵀA)⁻¹]₀₀ is the leverage of the point for the plane fit A (the variance of the
plane's prediction there over that of one depth), so a point at a corner or beside a gap, whose
plane is extrapolated from neighbours on one side, is tested against the prediction's own
uncertainty. Without it, one noisy neighbour tilting a sparse neighbourhood flagged the good
corner points (a 4 × 6 window grid with 13 valid points: 3 of them, RESULTS.md).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike, Bool, Float

from lffsi_jax._types import FloatLike


@eqx.filter_jit
def plane_outlier_test(
    xyz: Float[ArrayLike, "n 3"],
    valid: Bool[ArrayLike, " n"],
    counts: tuple,
    *,
    eps: Float[ArrayLike, " n"] | FloatLike,
    threshold: FloatLike = 2.0,
    radius: int = 2,
) -> tuple[Bool[ArrayLike, " n"], Float[ArrayLike, " n"]]:
    """Outlier flags and normalised residuals of the points' depths.

    xyz: (n, 3) points, mm, in window-grid order (``counts`` = (rows, cols), n = rows·cols).
    valid: (n,) the points that take part; the others neither predict nor are tested.
    eps: the depth noise level, mm (scalar or per point, e.g. the triangulation σ_z).
    radius: neighbourhood half-width in windows (2: the 24 surrounding windows).
    Returns ``(outlier, residual)``, residual = |z − plane| / ((spread + eps)·√(1 + h)); points
    with fewer than 4 valid neighbours, or collinear ones, are not tested (not outliers,
    residual NaN).
    """
    rows, cols = counts
    n = rows * cols
    if xyz.shape != (n, 3) or valid.shape != (n,):
        raise ValueError(
            f"xyz must be ({n}, 3) and valid ({n},) for counts {counts}, "
            f"got {xyz.shape}, {valid.shape}"
        )
    g = jnp.where(valid[:, None], xyz, jnp.nan).reshape(rows, cols, 3)
    g = jnp.pad(g, ((radius, radius), (radius, radius), (0, 0)), constant_values=jnp.nan)
    offs = [
        (dy, dx)
        for dy in range(-radius, radius + 1)
        for dx in range(-radius, radius + 1)
        if (dy, dx) != (0, 0)
    ]
    nb = jnp.stack(
        [g[radius + dy : radius + dy + rows, radius + dx : radius + dx + cols] for dy, dx in offs],
        2,
    )
    centre = xyz.reshape(rows, cols, 3)
    ok = jnp.all(jnp.isfinite(nb), -1)  # (rows, cols, m)
    w = ok.astype(xyz.dtype)
    dx = jnp.where(ok, nb[..., 0] - centre[..., None, 0], 0.0)
    dy = jnp.where(ok, nb[..., 1] - centre[..., None, 1], 0.0)
    z = jnp.where(ok, nb[..., 2], 0.0)
    a = jnp.stack([w, dx, dy], -1)  # (rows, cols, m, 3) design rows, zero for missing neighbours
    ata = jnp.einsum("rcmi,rcmj->rcij", a, a)
    atz = jnp.einsum("rcmi,rcm->rci", a, z)
    scale = jnp.maximum(jnp.max(jnp.abs(ata), axis=(-2, -1), keepdims=True), 1e-30)
    det = jnp.linalg.det(ata / scale)
    usable = (jnp.sum(ok, -1) >= 4) & (det > 1e-9)
    e0 = jnp.broadcast_to(jnp.eye(3, dtype=xyz.dtype)[:, 0], atz.shape)
    sol = jnp.linalg.solve(
        jnp.where(usable[..., None, None], ata, jnp.eye(3)), jnp.stack([atz, e0], -1)
    )
    coef, leverage = sol[..., 0], sol[..., 0, 1]  # plane; [(AᵀA)⁻¹]₀₀
    fit = coef[..., 0:1] + coef[..., 1:2] * dx + coef[..., 2:3] * dy
    spread = jnp.nanmedian(jnp.where(ok, jnp.abs(z - fit), jnp.nan), axis=-1)
    eps = jnp.broadcast_to(jnp.asarray(eps, xyz.dtype), (n,)).reshape(rows, cols)
    tol = (spread + eps) * jnp.sqrt(1.0 + jnp.maximum(leverage, 0.0))
    res = jnp.abs(centre[..., 2] - coef[..., 0]) / tol
    res = jnp.where(usable & valid.reshape(rows, cols), res, jnp.nan).reshape(n)
    return jnp.where(jnp.isfinite(res), res > threshold, False), res
