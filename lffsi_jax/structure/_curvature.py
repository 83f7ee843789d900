"""Principal curvatures of a height field z = f(x, y) from its shape operator.

With p = f_x, q = f_y, W = √(1 + p² + q²) and the normal n = (−p, −q, 1)/W (towards +z, away
from the camera), the first and second fundamental forms are
I = [[1 + p², pq], [pq, 1 + q²]], II = [[f_xx, f_xy], [f_xy, f_yy]] / W, and the principal
curvatures are the eigenvalues of the shape operator I⁻¹ II:
H = (E N − 2 F M + G L) / (2 (E G − F²)), K = (L N − M²)/(E G − F²), κ₁,₂ = H ± √(H² − K).
Sign: κ > 0 where the surface bends towards +z, e.g. z = a(x² + y²) with a > 0 (a bulge towards
the camera). Units: 1/mm for heights and coordinates in mm.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike


def mean_gaussian_curvature(
    fx, fy, fxx, fxy, fyy
) -> tuple[Float[ArrayLike, "..."], Float[ArrayLike, "..."]]:
    """(H, K): mean and Gaussian curvature from the first and second derivatives of f (any
    broadcast shape; 1/mm and 1/mm² for mm)."""
    e, f, g = 1 + fx * fx, fx * fy, 1 + fy * fy
    w = jnp.sqrt(1 + fx * fx + fy * fy)
    l_, m, n = fxx / w, fxy / w, fyy / w
    det = e * g - f * f
    return (e * n - 2 * f * m + g * l_) / (2 * det), (l_ * n - m * m) / det


def principal_curvatures(
    fx, fy, fxx, fxy, fyy
) -> tuple[Float[ArrayLike, "..."], Float[ArrayLike, "..."]]:
    """(κ₁, κ₂), κ₁ ≥ κ₂, from the first and second derivatives of f (any broadcast shape)."""
    h, k = mean_gaussian_curvature(fx, fy, fxx, fxy, fyy)
    root = jnp.sqrt(jnp.maximum(h * h - k, 0.0))
    return h + root, h - root


def max_principal_curvature(k1, k2) -> Float[ArrayLike, "..."]:
    """The principal curvature of larger magnitude (signed)."""
    return jnp.where(jnp.abs(k1) >= jnp.abs(k2), k1, k2)


@eqx.filter_jit
def height_curvature(
    z: Float[ArrayLike, "*batch ny nx"], dx: FloatLike, dy: FloatLike
) -> dict[str, Float[ArrayLike, "*batch ny nx"]]:
    """Curvatures of a gridded height field (rows along y, spacing ``dy``; columns along x,
    spacing ``dx``; mm) by second-order central differences (first-order one-sided on the outer
    nodes). Leading axes (e.g. frames) are batched; NaN nodes (no surface) make their
    neighbours' curvatures NaN.

    Returns ``k1``, ``k2`` (κ₁ ≥ κ₂), ``k_max`` (larger magnitude), ``mean`` H (1/mm) and
    ``gauss`` K (1/mm²); H and K come straight from the fundamental forms (not from κ₁, κ₂).
    """
    if z.ndim < 2 or min(z.shape[-2:]) < 3:
        raise ValueError(f"z must be a (…, ny, nx) grid of at least 3×3 nodes, got shape {z.shape}")
    fy, fx = jnp.gradient(z, dy, dx, axis=(-2, -1))
    fxy, fxx = jnp.gradient(fx, dy, dx, axis=(-2, -1))
    fyy = jnp.gradient(fy, dy, axis=-2)
    h, k = mean_gaussian_curvature(fx, fy, fxx, fxy, fyy)
    root = jnp.sqrt(jnp.maximum(h * h - k, 0.0))
    k1, k2 = h + root, h - root
    return {"k1": k1, "k2": k2, "k_max": max_principal_curvature(k1, k2), "mean": h, "gauss": k}
