"""Inverse-DLFC triangulation: world points (x, y, z) from their image positions in many views.

For one object point seen at (s, t)_k in perspectives (u, v)_k, solve
min over (x, y, z) of Σ_k w_k ‖P(x, y, z, u_k, v_k) − (s, t)_k‖² with Levenberg–Marquardt
(optimistix), vmapped over points. The DLFC polynomial is first reduced, per view, to a
polynomial in (x, y, z) alone (its (u, v) factors are constants), which makes each residual
evaluation a small matrix product.

Depth near the focal plane: there every view sees a point in the same lenslet, so the image
positions move by less than a lenslet across the views and depth is only resolved as well as
sub-lenslet positions are measured; it is ill-posed for features no larger than a lenslet.
``sigma`` (mm) adds a focal-band term for that (see :func:`triangulate`), so z uncertainty is
large there by construction.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import ArrayLike, Bool, Float, Int

from lffsi_jax._types import FloatLike, NumArray
from lffsi_jax.calib._dlfc import DLFC, powers


class Triangulation(NamedTuple):
    """Per-point result of :func:`triangulate` (n points).

    xyz: (n, 3) mm. rms: (n,) RMS of the 2D reprojection error over valid views, lenslets.
    converged: (n,) bool: solver succeeded, ≥ 2 valid views, finite, full-rank Jacobian.
    sigma: (n, 3) 1σ uncertainty of x, y, z, mm (Gauss–Newton covariance + focal-band term).
    n_valid: (n,) number of valid views used. steps: (n,) LM iterations.
    """

    xyz: Float[ArrayLike, "n 3"]
    rms: Float[ArrayLike, " n"]
    converged: Bool[ArrayLike, " n"]
    sigma: Float[ArrayLike, "n 3"]
    n_valid: Int[ArrayLike, " n"]
    steps: Int[ArrayLike, " n"]


def _reduction(dlfc: DLFC):
    """Static split of the monomials into an (x, y, z) part and a (u, v) part."""
    e = dlfc.exponents
    xyz_e, inverse = np.unique(e[:, :3], axis=0, return_inverse=True)
    onehot = (inverse.reshape(-1)[:, None] == np.arange(xyz_e.shape[0])[None, :]).astype(np.float32)
    return xyz_e, e[:, 3:], onehot


def _view_coeffs(dlfc: DLFC, uv: Float[ArrayLike, "k 2"]) -> Float[ArrayLike, "m k 2"]:
    """Coefficients of the per-view polynomials in normalised (x, y, z)."""
    _, uv_e, onehot = _reduction(dlfc)
    q = (uv - dlfc.center[None, 3:]) / dlfc.half_range[None, 3:]  # (k, 2)
    pw = powers(q, dlfc.degree)  # (k, 2, K+1)
    n = pw[:, 0, uv_e[:, 0]] * pw[:, 1, uv_e[:, 1]]  # (k, n_terms)
    return jnp.einsum("jm,kj,jc->mkc", jnp.asarray(onehot, dtype=q.dtype), n, dlfc.coeffs)


def _monomials(y: Float[ArrayLike, "3"], xyz_e: NumArray) -> Float[ArrayLike, " m"]:
    pw = powers(y, int(xyz_e.max()))  # (3, K+1)
    return pw[0, xyz_e[:, 0]] * pw[1, xyz_e[:, 1]] * pw[2, xyz_e[:, 2]]


def _residual_fn(coef, st, w, xyz_e):
    """Weighted residuals (k, 2), lenslets, of normalised (x, y, z) for one point."""
    k = st.shape[0]

    def residual(y):
        return ((_monomials(y, xyz_e) @ coef.reshape(coef.shape[0], -1)).reshape(k, 2) - st) * w[
            :, None
        ]

    return residual


def _start(residual, dtype):
    """Linear start: one Gauss–Newton step from the middle of the calibrated volume."""
    y_mid = jnp.zeros(3, dtype=dtype)
    r0, j0 = _rj(residual, y_mid)
    y0 = jnp.linalg.solve(j0.T @ j0 + 1e-6 * jnp.eye(3, dtype=dtype), -j0.T @ r0)
    return jnp.where(jnp.all(jnp.isfinite(y0)), jnp.clip(y0, -3.0, 3.0), y_mid)


def _rj(residual, y):
    """Flattened residual and its Jacobian (forward mode: 3 unknowns)."""
    f = lambda yy: residual(yy).reshape(-1)  # noqa: E731
    r, jvp = jax.linearize(f, y)
    return r, jax.vmap(jvp, out_axes=1)(jnp.eye(3, dtype=y.dtype))


def _optimistix_point(coef, st, w, xyz_e, max_steps, rtol, atol):
    residual = _residual_fn(coef, st, w, xyz_e)
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    sol = optx.least_squares(
        lambda y, _: residual(y),
        solver,
        _start(residual, st.dtype),
        max_steps=max_steps,
        throw=False,
    )
    return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]


def _lm_point(coef, st, w, xyz_e, max_steps, rtol, atol):
    """Levenberg–Marquardt (Marquardt scaling) for one point, as a bounded while-loop.

    Stops when the proposed step is below ``atol + rtol·|y|`` in every coordinate, whether or
    not it lowers the loss (so round-off at the noise floor does not keep it iterating).
    """
    residual = _residual_fn(coef, st, w, xyz_e)
    y0 = _start(residual, st.dtype)
    eye = jnp.eye(3, dtype=st.dtype)

    def cond(c):
        return (~c[4]) & (c[5] < max_steps)

    def body(c):
        y, loss, lam, _, _, it = c
        r, j = _rj(residual, y)
        a, g = j.T @ j, j.T @ r
        d = jnp.diagonal(a)
        step = jnp.linalg.solve(a + lam * jnp.diag(d) + 1e-12 * jnp.max(d) * eye, -g)
        y_new = y + step
        loss_new = jnp.sum(residual(y_new) ** 2)
        accept = jnp.isfinite(loss_new) & (loss_new <= loss)
        small = jnp.all(jnp.abs(step) <= atol + rtol * jnp.abs(y))
        y = jnp.where(accept, y_new, y)
        return (
            y,
            jnp.where(accept, loss_new, loss),
            jnp.where(accept, lam * 0.3, lam * 4.0),
            small,
            small,
            it + 1,
        )

    init = (
        y0,
        jnp.sum(residual(y0) ** 2),
        jnp.asarray(1e-3, st.dtype),
        jnp.asarray(False),
        jnp.asarray(False),
        jnp.asarray(0),
    )
    y, _, _, _, done, it = jax.lax.while_loop(cond, body, init)
    return y, done, it


def _statistics(coef, st, w, xyz_e, y, half, sigma_floor, focal_resolution):
    """RMS, Gauss–Newton σ (mm) with the focal-band term, valid-view count, Jacobian rank check."""
    k = st.shape[0]
    residual = _residual_fn(coef, st, w, xyz_e)
    r, jac = _rj(residual, y)
    jac = jac / half[None, :]  # per mm
    n_valid = jnp.sum(w > 0)
    ss = jnp.sum(r**2)
    rms = jnp.sqrt(ss / jnp.maximum(n_valid, 1))
    jtj = jac.T @ jac
    s2 = jnp.maximum(ss / jnp.maximum(2 * n_valid - 3, 1), sigma_floor**2)
    sig = jnp.sqrt(jnp.abs(jnp.diagonal(s2 * jnp.linalg.inv(jtj))))
    # focal band: model positions spread by less than ``focal_resolution`` across the views
    wn = (w > 0).astype(st.dtype)
    safe_w = jnp.where(w > 0, w, 1.0)[:, None]
    model = r.reshape(k, 2) / safe_w + st
    g = jac[:, 2].reshape(k, 2) / safe_w

    def spread(v):
        mean = jnp.sum(v * wn[:, None], 0) / jnp.maximum(jnp.sum(wn), 1)
        return 2 * jnp.max(jnp.linalg.norm(v - mean[None, :], axis=1) * wn)

    res = jnp.maximum(focal_resolution, 1e-12)
    band = (
        res
        / jnp.maximum(spread(g), 1e-12)
        / jnp.sqrt(3.0)
        * jnp.clip(1.0 - spread(model) / res, 0.0, 1.0)
    )
    sig = sig.at[2].set(jnp.sqrt(sig[2] ** 2 + jnp.where(focal_resolution > 0, band, 0.0) ** 2))
    ok = (n_valid >= 2) & jnp.all(jnp.isfinite(y)) & jnp.isfinite(rms) & (jnp.linalg.det(jtj) > 0)
    return rms, sig, n_valid, ok & jnp.all(jnp.isfinite(sig))


@eqx.filter_jit
def triangulate(
    dlfc: DLFC,
    st: Float[ArrayLike, "n k 2"],
    uv: Float[ArrayLike, "_k 2"] | Float[ArrayLike, "n _k 2"],  # k validated, with a message
    valid: Bool[ArrayLike, "n k"] | None = None,
    *,
    max_steps: int = 64,
    rtol: FloatLike = 1e-6,
    atol: FloatLike = 1e-6,
    sigma_floor: FloatLike = 0.0,
    focal_resolution: FloatLike = 0.5,
    method: str = "lm",
) -> Triangulation:
    """Triangulate n points, each seen at ``st[i, k]`` (lenslets) in perspective ``uv[k]`` (px).

    Args:
        dlfc: the calibration (:func:`fit_dlfc`).
        st: image positions, (n, k, 2), lenslets; entries with ``valid`` False are ignored
            (their values may be anything finite or NaN).
        uv: the k perspectives (px), shared by all points (k, 2) or per point (n, k, 2).
        valid: (n, k) mask of static shape; default all True.
        max_steps: LM iteration cap; points that hit it are flagged not converged.
        rtol, atol: LM tolerances on the normalised coordinates (each axis spans [-1, 1]
            over the calibrated volume).
        sigma_floor: lower bound on the per-coordinate image noise used for ``sigma``, lenslets.
        focal_resolution: resolvable image shift, lenslets. Where the model positions of the
            point span less than this across the views (near the focal plane, where depth is
            ill-posed), σ_z gains a term up to z_band/√3 with z_band the depth change that
            spreads the views by ``focal_resolution``. 0 disables it.
        method: ``"lm"`` (default): Levenberg–Marquardt written as one bounded while-loop per
            point, vmapped; ``"optimistix"``: ``optimistix.LevenbergMarquardt`` (throw=False)
            per point, vmapped (same minimiser, several times slower when batched).

    Returns:
        :class:`Triangulation`; non-converged points are flagged in ``converged`` (their
        values are the last iterate), never silently mixed with good ones.
    """
    st = jnp.asarray(st)
    dtype = dlfc.coeffs.dtype
    if st.ndim != 3 or st.shape[2] != 2:
        raise ValueError(f"st must be (n_points, n_views, 2), got {st.shape}")
    n, k = st.shape[:2]
    uv = jnp.asarray(uv, dtype=dtype)
    if uv.shape not in ((k, 2), (n, k, 2)):
        raise ValueError(
            f"uv must be ({k}, 2) or ({n}, {k}, 2) to match st {st.shape}, got {uv.shape}"
        )
    valid = jnp.ones((n, k), bool) if valid is None else jnp.asarray(valid, bool)
    if valid.shape != (n, k):
        raise ValueError(f"valid must be ({n}, {k}) to match st, got {valid.shape}")
    valid = valid & jnp.all(jnp.isfinite(st), axis=-1)
    st = jnp.where(valid[..., None], st, 0.0).astype(dtype)
    w = valid.astype(dtype)
    xyz_e, _, _ = _reduction(dlfc)
    half = dlfc.half_range[:3].astype(dtype)
    if method not in ("lm", "optimistix"):
        raise ValueError(f"method must be 'lm' or 'optimistix', got {method!r}")
    solve = _lm_point if method == "lm" else _optimistix_point

    def one(coef, s, ww):
        y, ok, steps = solve(coef, s, ww, xyz_e, max_steps, rtol, atol)
        rms, sig, nv, good = _statistics(coef, s, ww, xyz_e, y, half, sigma_floor, focal_resolution)
        return y, rms, ok & good, sig, nv, steps

    if uv.ndim == 2:
        coef = _view_coeffs(dlfc, uv)
        y, rms, ok, sig, nv, steps = jax.vmap(lambda s, ww: one(coef, s, ww))(st, w)
    else:
        y, rms, ok, sig, nv, steps = jax.vmap(lambda u, s, ww: one(_view_coeffs(dlfc, u), s, ww))(
            uv, st, w
        )
    xyz = dlfc.center[None, :3] + dlfc.half_range[None, :3] * y
    return Triangulation(xyz, rms, ok, sig, nv.astype(jnp.int32), steps.astype(jnp.int32))
