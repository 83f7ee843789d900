"""Fitted surfaces over a point cloud: a weighted bivariate polynomial, and a smoothness-
regularised height grid solved by least squares with optimistix, both with robust
(MAD-based) outlier rejection.

Smooth fit: heights z_ij on a regular (ny, nx) grid over the points' extent minimise

    Σ_p w_p (B_p z − z_p)²  +  λ · A · Σ_nodes (z_xx² + 2 z_xy² + z_yy²)

(B_p: bilinear interpolation at point p; the penalty is the discrete thin-plate energy, whose
null space is planes, so a plane is fitted without bias; A = cell area makes λ independent of
the grid spacing, in mm² for heights in mm … λ = 0 is a pure bilinear fit). The problem is
linear. Default (``dense``): the normal equations assembled exactly (bilinear weights
scattered into BᵀWB, the thin-plate operator's LᵀL from its columns) and solved by Cholesky,
about the plane fit (a 32×32 grid over 2 k points: ~0.1 s). Matrix-free alternative:
``optimistix.GaussNewton`` (one step gives the minimiser) with a normal-equations CG solve
(lineax), for grids too large for an (nodes × nodes) matrix. Robust rounds: points whose
residual exceeds ``robust_k`` × 1.4826 × MAD get zero weight and the fit is repeated
(``fori_loop``).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import lineax as lx
import optimistix as optx
from jax import lax
from jaxtyping import ArrayLike, Bool, Float

from lffsi_jax._types import FloatLike


class HeightGrid(eqx.Module):
    """A height field z(x, y) on a regular grid.

    x: (nx,) mm. y: (ny,) mm. z: (ny, nx) mm. support: (ny, nx) bool: a valid point lies within
    one cell of the node (elsewhere the surface is extrapolated by the smoothness term).
    outlier: (n,) bool, the points rejected by the robust rounds (same order as the input).
    """

    x: Float[ArrayLike, " nx"]
    y: Float[ArrayLike, " ny"]
    z: Float[ArrayLike, "ny nx"]
    support: Bool[ArrayLike, "ny nx"]
    outlier: Bool[ArrayLike, " n"]

    @property
    def spacing(self) -> tuple[Float[ArrayLike, ""], Float[ArrayLike, ""]]:
        return self.x[1] - self.x[0], self.y[1] - self.y[0]

    def __call__(self, xy: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "..."]:
        """Bilinear height at points ``xy`` (mm), constant beyond the grid."""
        return _bilinear(self.z, self.x, self.y, xy)


def _cell(x, y, xy):
    fx = jnp.clip((xy[..., 0] - x[0]) / (x[1] - x[0]), 0.0, x.shape[0] - 1.0)
    fy = jnp.clip((xy[..., 1] - y[0]) / (y[1] - y[0]), 0.0, y.shape[0] - 1.0)
    ix = jnp.clip(jnp.floor(fx).astype(jnp.int32), 0, x.shape[0] - 2)
    iy = jnp.clip(jnp.floor(fy).astype(jnp.int32), 0, y.shape[0] - 2)
    return ix, iy, fx - ix, fy - iy


def _bilinear(z, x, y, xy):
    ix, iy, tx, ty = _cell(x, y, xy)
    return (1 - ty) * ((1 - tx) * z[iy, ix] + tx * z[iy, ix + 1]) + ty * (
        (1 - tx) * z[iy + 1, ix] + tx * z[iy + 1, ix + 1]
    )


def _thin_plate(z, hx, hy):
    zxx = (z[:, 2:] - 2 * z[:, 1:-1] + z[:, :-2]) / hx**2
    zyy = (z[2:, :] - 2 * z[1:-1, :] + z[:-2, :]) / hy**2
    zxy = (z[1:, 1:] - z[1:, :-1] - z[:-1, 1:] + z[:-1, :-1]) / (hx * hy)
    return zxx, zyy, zxy


class Polynomial(eqx.Module):
    """Bivariate polynomial z = Σ c_ij q_x^i q_y^j of normalised q = (xy − centre)/scale."""

    coef: Float[ArrayLike, " m"]
    centre: Float[ArrayLike, "2"]
    scale: Float[ArrayLike, ""]
    order: int = eqx.field(static=True)

    def __call__(self, xy: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "..."]:
        """Height (mm) at ``xy`` (mm)."""
        return _poly_terms(xy, self.order, self.centre, self.scale) @ self.coef


def _poly_terms(xy, order, centre, scale):
    q = (xy - centre.reshape((1,) * (xy.ndim - 1) + (2,))) / scale
    return jnp.stack(
        [q[..., 0] ** i * q[..., 1] ** j for i in range(order + 1) for j in range(order + 1 - i)],
        -1,
    )


@eqx.filter_jit
def fit_polynomial(
    xyz: Float[ArrayLike, "n 3"],
    weight: Float[ArrayLike, " n"],
    order: int = 2,
    *,
    n_robust: int = 3,
    robust_k: FloatLike = 3.0,
):
    """Weighted least-squares bivariate polynomial z = Σ c_ij x^i y^j (total degree ≤ ``order``)
    with robust rounds; returns ``(Polynomial, outlier)``: the fitted surface (callable on
    ``xy``, mm) and the (n,) rejected-point mask. Points with weight 0 or NaN are ignored."""
    w0 = jnp.where(jnp.all(jnp.isfinite(xyz), -1), weight, 0.0)
    p = jnp.where(w0[:, None] > 0, xyz, 0.0)
    sw = jnp.maximum(jnp.sum(w0), 1e-12)
    centre = jnp.sum(p[:, :2] * w0[:, None], 0) / sw
    scale = jnp.maximum(jnp.max(jnp.abs(p[:, :2] - centre[None, :]) * (w0[:, None] > 0)), 1e-6)
    a = _poly_terms(p[:, :2], order, centre, scale)

    def solve(w):
        sq = jnp.sqrt(w)[:, None]
        coef, *_ = jnp.linalg.lstsq(a * sq, p[:, 2] * sq[:, 0])
        return coef

    def rnd(_, w):
        r = a @ solve(w) - p[:, 2]
        return w0 * _inlier(r, w0 > 0, w > 0, robust_k)

    w = lax.fori_loop(0, n_robust, rnd, w0)
    coef = solve(w)
    return Polynomial(coef, centre, scale, order), (w0 > 0) & (w == 0)


def _inlier(r, usable, current, k):
    ar = jnp.abs(r)
    med = jnp.nanmedian(jnp.where(current & usable, ar, jnp.nan))
    lim = k * 1.4826 * jnp.where(jnp.isfinite(med), med, jnp.inf) + 1e-6
    return (ar <= lim).astype(r.dtype)


@eqx.filter_jit
def fit_smooth_surface(
    xyz: Float[ArrayLike, "n 3"],
    weight: Float[ArrayLike, " n"],
    shape: tuple[int, int] = (32, 32),
    lam: FloatLike = 1.0,
    *,
    n_robust: int = 3,
    robust_k: FloatLike = 3.0,
    dense: bool = True,
    cg_steps: int = 2000,
    cg_tol: FloatLike = 1e-4,
) -> HeightGrid:
    """Smoothness-regularised height grid over the points (see the module doc).

    Args:
        xyz: (n, 3) points, mm; rows with NaN or zero ``weight`` are ignored.
        weight: (n,) data weights (e.g. the point confidence), ≥ 0.
        shape: grid nodes (ny, nx), static; the grid spans the used points' x, y extent.
        lam: smoothness weight λ, mm² (see the module doc); larger is smoother.
        n_robust, robust_k: robust rounds and their MAD multiple.
        dense: solve the assembled normal equations by Cholesky (exact for any λ; memory
            nodes² floats); False: optimistix Gauss–Newton with matrix-free normal-equations
            CG (large grids; converges poorly for λ ≫ 1 mm²).
        cg_steps, cg_tol: iteration cap and relative/absolute tolerance of the normal-equations
            CG solve (float32: tolerances below ~1e-5 are not reachable).
    """
    ny, nx = shape
    if ny < 3 or nx < 3:
        raise ValueError(f"the height grid needs at least 3×3 nodes, got shape {shape}")
    w0 = jnp.where(jnp.all(jnp.isfinite(xyz), -1), jnp.asarray(weight, xyz.dtype), 0.0)
    use = w0 > 0
    p = jnp.where(use[:, None], xyz, 0.0)
    big = jnp.asarray(jnp.inf, xyz.dtype)
    lo = jnp.min(jnp.where(use[:, None], p[:, :2], big), 0)
    hi = jnp.max(jnp.where(use[:, None], p[:, :2], -big), 0)
    ok = jnp.all(hi > lo)
    lo, hi = jnp.where(ok, lo, -1.0), jnp.where(ok, hi, 1.0)
    x = jnp.linspace(lo[0], hi[0], nx)
    y = jnp.linspace(lo[1], hi[1], ny)
    hx, hy = x[1] - x[0], y[1] - y[0]
    ix, iy, tx, ty = _cell(x, y, p[:, :2])
    plane, _ = fit_polynomial(xyz, w0, 1, n_robust=1)
    gx, gy = jnp.meshgrid(x, y)
    z0 = plane(jnp.stack([gx, gy], -1))
    z0 = jnp.where(jnp.isfinite(z0), z0, 0.0)

    def interp(z):
        return (1 - ty) * ((1 - tx) * z[iy, ix] + tx * z[iy, ix + 1]) + ty * (
            (1 - tx) * z[iy + 1, ix] + tx * z[iy + 1, ix + 1]
        )

    def penalty(z):
        """The thin-plate rows L z (linear in z), weighted by √(λ A)."""
        zxx, zyy, zxy = _thin_plate(z, hx, hy)
        s = jnp.sqrt(lam * hx * hy)
        return s * zxx, s * zyy, jnp.sqrt(2.0) * s * zxy

    def residuals(z, w):
        return jnp.sqrt(w) * (interp(z) - p[:, 2]), *penalty(z)

    n_nodes = ny * nx
    if dense:
        corners = jnp.stack(
            [iy * nx + ix, iy * nx + ix + 1, (iy + 1) * nx + ix, (iy + 1) * nx + ix + 1], -1
        )
        bil = jnp.stack([(1 - ty) * (1 - tx), (1 - ty) * tx, ty * (1 - tx), ty * tx], -1)  # (n, 4)

        def smooth_rows(zf):
            return jnp.concatenate([r.reshape(-1) for r in penalty(zf.reshape(ny, nx))])

        cols = jax.vmap(smooth_rows)(jnp.eye(n_nodes, dtype=xyz.dtype))  # column j of L is cols[j]
        ltl = cols @ cols.T
        z0f = z0.reshape(-1)

        def solve(w):
            ww = w[:, None] * bil
            h = (
                jnp.zeros((n_nodes, n_nodes), xyz.dtype)
                .at[corners[:, :, None], corners[:, None, :]]
                .add(ww[:, :, None] * bil[:, None, :])
                + ltl
            )
            b = jnp.zeros(n_nodes, xyz.dtype).at[corners].add(ww * p[:, 2:3])
            ridge = 1e-7 * jnp.trace(h) / n_nodes  # keeps an empty fit (no data) finite: z = plane
            fac = jsl.cho_factor(h + ridge * jnp.eye(n_nodes, dtype=h.dtype))
            return (z0f + jsl.cho_solve(fac, b - h @ z0f)).reshape(ny, nx)
    else:
        linear = lx.Normal(lx.CG(rtol=cg_tol, atol=cg_tol, max_steps=cg_steps))
        solver = optx.GaussNewton(rtol=1e-6, atol=1e-6, linear_solver=linear)

        def solve(w):
            sol = optx.least_squares(residuals, solver, z0, args=w, max_steps=2, throw=False)
            return sol.value

    def rnd(_, w):
        r = interp(solve(w)) - p[:, 2]
        return w0 * _inlier(r, use, w > 0, robust_k)

    w = lax.fori_loop(0, n_robust, rnd, w0)
    z = solve(w)
    near = (jnp.abs(gx[None] - p[:, 0, None, None]) <= hx) & (
        jnp.abs(gy[None] - p[:, 1, None, None]) <= hy
    )
    support = jnp.any(near & (w > 0)[:, None, None], axis=0)
    return HeightGrid(x, y, z, support & ok, use & (w == 0))
