"""Rectified views: lines of sight that are affine per depth slice up to a smooth warp of each
view (main-lens distortion, a calibration's higher-order terms).

The factored MART geometry needs ``[s, t]_k = L_z @ [i, j] + o_{k,z}`` (``_projector.py``). A
distorted main lens bends that map by a displacement of the image on the microlens array,
which does not depend on depth: ``[s, t]_k = a + P_k(a)`` with ``a`` the affine map and
``P_k`` a low-order polynomial of the view position. :func:`fit_warp` fits ``P_k`` (shared by
all slices) together with the affine part; :func:`rectify_views` resamples each view through
its warp once, so that MART runs on the affine geometry unchanged. Measured on the Table-1
camera with ``k1 = 2e-3 mm⁻²``: the affine factorisation deviates 0.117 px, the cubic warp
leaves 1.5e-5 px.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from lffsi_jax._types import NumArray

DEGREE = 3  # total degree of each view's warp polynomial
ITERATIONS = 4  # alternations of affine and warp fits (converged after 2-3 on the distorted set)


class ViewWarp(eqx.Module):
    """Per-view displacement ``P_k(p)`` (view px) at rectified view position ``p = (s, t)``.

    coef: ``(K, n_terms, 2)`` coefficients of the monomials ``x^a y^b`` (a + b ≤ degree) of
        ``(x, y) = (p − centre) / scale``. degree: static.
    """

    coef: Float[Array, "K n 2"]
    centre: Float[Array, "2"]
    scale: Float[Array, "2"]
    degree: int = eqx.field(static=True, default=DEGREE)

    def offset(self, p: Float[ArrayLike, "*b 2"], k: int | Array) -> Float[Array, "*b 2"]:
        """``P_k(p)``: the measured view position is ``p + P_k(p)``."""
        t = _terms(jnp.asarray(p), self.centre, self.scale, self.degree)
        return t @ self.coef[k]


def _terms(p, centre, scale, degree: int):
    lead = (1,) * (p.ndim - 1)
    x, y = jnp.moveaxis(
        (p - jnp.reshape(centre, (*lead, 2))) / jnp.reshape(scale, (*lead, 2)), -1, 0
    )
    return jnp.stack([x**a * y**b for a in range(degree + 1) for b in range(degree + 1 - a)], -1)


def fit_warp(
    st: NumArray,
    factor: Callable[[NumArray], NumArray],
    degree: int = DEGREE,
    iterations: int = ITERATIONS,
) -> tuple[NumArray, ViewWarp, float]:
    """Fit ``st ≈ a + P_k(a)`` with ``a = factor(st − P)`` affine per slice.

    st: ``(K, nz, m, 2)`` projector samples, view px. factor: the affine factorisation,
        ``(K, nz, m, 2)`` targets → their affine prediction ``(K, nz, m, 2)``.
    Returns the rectified targets ``st − P_k(a)`` (what the affine part is fitted to), the
    warp, and the largest deviation left, px.
    """
    st = np.asarray(st, np.float64)
    k, m = st.shape[0], st.shape[1] * st.shape[2]
    target, coef = st, None
    for _ in range(iterations):
        a = np.asarray(factor(target), np.float64).reshape(k, m, 2)
        centre, scale = a.reshape(-1, 2).mean(0), np.maximum(a.reshape(-1, 2).std(0), 1e-9)
        t = np.asarray(_terms(jnp.asarray(a), centre, scale, degree), np.float64)  # (K, m, n)
        r = st.reshape(k, m, 2) - a
        coef = np.stack([np.linalg.lstsq(t[i], r[i], rcond=None)[0] for i in range(k)])
        target = st - np.einsum("kmn,knc->kmc", t, coef).reshape(st.shape)
    a = np.asarray(factor(target), np.float64).reshape(k, m, 2)
    pred = a + np.einsum(
        "kmn,knc->kmc", np.asarray(_terms(jnp.asarray(a), centre, scale, degree)), coef
    )
    left = float(np.max(np.abs(st.reshape(k, m, 2) - pred)))
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return target, ViewWarp(f32(coef), f32(centre), f32(scale), degree), left


def _keys(f):
    """Keys cubic (a = −0.5) weights of the taps at −1, 0, 1, 2 for fraction ``f``."""
    a = -0.5
    d = jnp.stack([1 + f, f, 1 - f, 2 - f], -1)
    near = (a + 2) * d**3 - (a + 3) * d**2 + 1
    far = a * d**3 - 5 * a * d**2 + 8 * a * d - 4 * a
    return jnp.where(d <= 1, near, far)


def _sample(img, q):
    """``img (T, S)`` at positions ``q (T, S, 2)`` = (s, t) px, Keys cubic, edges clamped."""
    n_t, n_s = img.shape
    i0s, i0t = jnp.floor(q[..., 0]), jnp.floor(q[..., 1])
    ws, wt = _keys(q[..., 0] - i0s), _keys(q[..., 1] - i0t)  # (T, S, 4)
    off = jnp.arange(-1, 3).reshape(1, 1, 4)
    cs = jnp.clip(i0s[..., None].astype(jnp.int32) + off, 0, n_s - 1)
    rt = jnp.clip(i0t[..., None].astype(jnp.int32) + off, 0, n_t - 1)
    taps = img[rt[..., :, None], cs[..., None, :]]  # (T, S, 4, 4)
    return jnp.einsum("tsij,tsi,tsj->ts", taps, wt, ws)


@jax.jit
def rectify_views(views: Float[ArrayLike, "K T S"], warp: ViewWarp) -> Float[Array, "K T S"]:
    """Views ``(K, n_t, n_s)`` resampled on the rectified grid: pixel ``p`` of view ``k`` takes
    the value at ``p + P_k(p)`` (Keys cubic interpolation, edge pixels clamped)."""
    views = jnp.asarray(views, jnp.float32)
    n_t, n_s = views.shape[1:]
    t, s = jnp.meshgrid(
        jnp.arange(n_t, dtype=jnp.float32), jnp.arange(n_s, dtype=jnp.float32), indexing="ij"
    )
    p = jnp.stack([s, t], -1)

    def one(img, k):
        return _sample(img, p + warp.offset(p, k))

    return jax.vmap(one)(views, jnp.arange(views.shape[0]))
