"""Inverse-compositional Gauss–Newton (IC-GN) subpixel refinement of window disparities.

For each window (the subset, N×N pixels of the reference view centred on the window centre)
and each other view, find the first-order (affine) warp W(ξ; p) that maps the reference subset
onto the view by minimising the zero-normalised sum of squared differences (ZNSSD),
robust to the views' different brightness (vignetting). Inverse compositional (Baker &
Matthews 2004; Pan et al. 2013 for ZNSSD): the steepest-descent images J = ∇f ∂W/∂p and the
Hessian H = JᵀJ come from the reference subset once per window, each iteration samples the
view at the current warp (cubic B-spline) and updates W(p) ← W(p) ∘ W(Δp)⁻¹.

Warp parameters p = (v, v_y, v_x, u, u_y, u_x) in array order (row displacement and its
row/col derivatives, then column displacement and its derivatives), local coordinates
ξ = (row, col) − centre in px. The refined disparity is the translation (v, u) at the subset
centre: the displacement of the reference point at the window centre, as the bundle needs.

Iterations: a bounded ``while_loop`` (``max_iter``) vmapped over windows, ``lax.map`` over
views; a subset is flagged not converged if the update does not fall below ``tol`` px, the
ZNCC is below ``min_zncc``, or the result moves more than ``max_change`` px from the start.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import ArrayLike, Bool, Float

from lffsi_jax._types import FloatLike
from lffsi_jax.correlate import extract_windows, spline_coefficients, warp


class ICGNResult(NamedTuple):
    """disp: (n, K, 2) refined displacement (row, col), px. zncc: (n, K) zero-normalised
    correlation at the solution (1 = identical). converged: (n, K). iterations: (n, K)."""

    disp: Float[ArrayLike, "n K 2"]
    zncc: Float[ArrayLike, "n K"]
    converged: Bool[ArrayLike, "n K"]
    iterations: Float[ArrayLike, "n K"]


def _gradient(
    img: Float[ArrayLike, "H W"],
) -> tuple[Float[ArrayLike, "H W"], Float[ArrayLike, "H W"]]:
    """4th-order central differences (2nd order at the two outer pixels), px⁻¹."""

    def d(x, axis):
        g = jnp.gradient(x, axis=axis)
        p2, p1 = jnp.roll(x, -2, axis), jnp.roll(x, -1, axis)
        m1, m2 = jnp.roll(x, 1, axis), jnp.roll(x, 2, axis)
        g4 = (m2 - 8 * m1 + 8 * p1 - p2) / 12.0
        idx = jnp.arange(x.shape[axis])
        inner = (idx >= 2) & (idx < x.shape[axis] - 2)
        inner = inner.reshape([-1 if a == axis else 1 for a in range(x.ndim)])
        return jnp.where(inner, g4, g)

    return d(img, 0), d(img, 1)


def _affine(p):
    return jnp.array([[1.0 + p[1], p[2], p[0]], [p[4], 1.0 + p[5], p[3]], [0.0, 0.0, 1.0]], p.dtype)


def _params(a):
    return jnp.stack([a[0, 2], a[0, 0] - 1.0, a[0, 1], a[1, 2], a[1, 0], a[1, 1] - 1.0])


def _subset(coef, centre, xi, p):
    """View samples at centre + W(ξ; p); ξ (2, N, N)."""
    r = xi[0] * (1.0 + p[1]) + xi[1] * p[2] + p[0]
    c = xi[0] * p[4] + xi[1] * (1.0 + p[5]) + p[3]
    return warp(coef, jnp.stack([centre[0] + r, centre[1] + c]), 3, prefiltered=True)


def _solve_one(coef, centre, p0, f, fn, jac, hinv, xi, *, max_iter, tol, half):
    """IC-GN for one subset and one view; returns (p, zncc, converged, iterations)."""

    def residual(p):
        g = _subset(coef, centre, xi, p)
        g = g - jnp.mean(g)
        gn = jnp.sqrt(jnp.sum(g * g))
        return f - fn / jnp.maximum(gn, 1e-12) * g, gn

    def cond(c):
        _, it, done = c
        return (it < max_iter) & ~done

    def body(c):
        p, it, _ = c
        e, _ = residual(p)
        dp = -hinv @ (jac.T @ e.reshape(-1))
        a = _affine(p) @ jnp.linalg.inv(_affine(dp))
        p_new = _params(a)
        step = jnp.sqrt(dp[0] ** 2 + dp[3] ** 2) + half * jnp.max(
            jnp.abs(dp[jnp.array([1, 2, 4, 5])])
        )
        ok = jnp.all(jnp.isfinite(p_new))
        return jnp.where(ok, p_new, p), it + 1, (step < tol) | ~ok

    p, it, done = lax.while_loop(cond, body, (p0, jnp.asarray(0), jnp.asarray(False)))
    e, gn = residual(p)
    znssd = jnp.sum(e * e) / jnp.maximum(fn * fn, 1e-24)
    return p, 1.0 - 0.5 * znssd, done & (gn > 0), it


def icgn_refine(
    reference: Float[ArrayLike, "T S"],
    views: Float[ArrayLike, "K T S"],
    init: Float[ArrayLike, "n K 2"],
    grid,
    *,
    max_iter: int = 20,
    tol: FloatLike = 1e-3,
    min_zncc: FloatLike = 0.5,
    max_change: FloatLike = 0.5,
    shape: str = "affine",
    batch_size: int | None = None,
) -> ICGNResult:
    """Refine the displacement (row, col; px) of each window of ``grid`` (a
    ``correlate.WindowGrid`` on the reference; subset = its window) in each view.

    ``init``: starting displacements, e.g. the correlation result (NaN → 0, flagged).
    ``shape``: the subset's shape function, ``"affine"`` (first order, 6 parameters) or
    ``"translation"`` (2): for a surface whose disparity varies linearly across the subset the
    translation at the centre is still unbiased, and 4 fewer parameters mean less noise.
    """
    if shape not in ("affine", "translation"):
        raise ValueError(f"shape must be 'affine' or 'translation', got {shape!r}")
    mask = jnp.asarray(
        [1.0, 1.0, 1.0, 1.0, 1.0, 1.0] if shape == "affine" else [1.0, 0.0, 0.0, 1.0, 0.0, 0.0],
        jnp.float32,
    )
    n, k = init.shape[:2]
    if grid.n_windows != n or views.shape[0] != k or views.shape[1:] != reference.shape:
        raise ValueError(
            f"init must be (n_windows={grid.n_windows}, K={views.shape[0]}, 2) for views "
            f"{views.shape} and a grid on {reference.shape}; got {init.shape}"
        )
    ref = reference.astype(jnp.float32)
    gr, gc = _gradient(ref)
    cut = lambda img: extract_windows(img, grid).reshape(n, *grid.window)  # noqa: E731
    f_all, gr_all, gc_all = cut(ref), cut(gr), cut(gc)
    wr, wc = grid.window
    xi = jnp.asarray(
        np.stack(
            np.meshgrid(np.arange(wr) - (wr - 1) / 2, np.arange(wc) - (wc - 1) / 2, indexing="ij")
        ),
        jnp.float32,
    )
    centres = jnp.asarray(grid.positions().reshape(n, 2), jnp.float32)
    half = 0.5 * float(max(wr, wc))

    def prepare(f, fr, fc):
        fm = f - jnp.mean(f)
        fn = jnp.sqrt(jnp.sum(fm * fm))
        jac = (
            jnp.stack([fr, fr * xi[0], fr * xi[1], fc, fc * xi[0], fc * xi[1]], -1).reshape(-1, 6)
            * mask[None, :]
        )
        h = jac.T @ jac
        scale = jnp.maximum(jnp.max(jnp.diagonal(h)), 1e-12)
        # Frozen parameters (zero columns) get a unit diagonal, so their update is exactly 0.
        hinv = jnp.linalg.inv(h + jnp.diag(1e-9 * scale * mask + (1.0 - mask)))
        return fm, fn, jac, hinv

    fm, fn, jac, hinv = jax.vmap(prepare)(f_all, gr_all, gc_all)
    start = jnp.where(jnp.isfinite(init), init, 0.0)

    def per_view(xs):
        view, d0 = xs  # (T, S), (n, 2)
        coef = spline_coefficients(view.astype(jnp.float32), 3)
        p0 = jnp.concatenate([d0[:, :1], jnp.zeros((n, 2)), d0[:, 1:], jnp.zeros((n, 2))], -1)
        solve = lambda c, p, a, b, j, h: _solve_one(  # noqa: E731
            coef,
            c,
            p,
            a,
            b,
            j,
            h,
            xi,
            max_iter=max_iter,
            tol=tol,
            half=half,
        )
        return jax.vmap(solve)(centres, p0, fm, fn, jac, hinv)

    p, zncc, done, it = lax.map(
        per_view,
        (views, jnp.moveaxis(start, 1, 0)),
        batch_size=k if batch_size is None else batch_size,
    )
    disp = jnp.moveaxis(jnp.stack([p[..., 0], p[..., 3]], -1), 0, 1)  # (n, K, 2)
    zncc, done, it = (jnp.moveaxis(x, 0, 1) for x in (zncc, done, it))
    moved = jnp.linalg.norm(disp - start, axis=-1)
    ok = done & (zncc >= min_zncc) & (moved <= max_change) & jnp.all(jnp.isfinite(init), -1)
    ok = ok & (fn[:, None] > 0)
    return ICGNResult(jnp.where(ok[..., None], disp, jnp.nan), zncc, ok, it.astype(jnp.float32))
