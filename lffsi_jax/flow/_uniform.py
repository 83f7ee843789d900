"""Total projected intensity of a constant volume in closed form (issue 15.1).

The uniform MART start only needs ``Σ A 1``, the sum over all view pixels of the projection of
a volume of ones. On a separable geometry (``ViewGeometry.taps`` set) everything in the
projection of a constant slice factors into one profile per axis: the splat of a slice of ones
onto its footprint grid is the outer product of the two axes' deposit profiles, the bilinear
shift by a view's disparity is a 1-D shift per axis, and the crop to the view is a range per
axis. So ``Σ A 1 = Σ_{k,z} S_t(k, z) · S_s(k, z)``, ``S`` the in-view sum of a slice's shifted
profile: ``O(K · nz · (Hq + Wq))`` work instead of ``K · nz · Hq · Wq`` (the projection of
all views, the same as a MART sweep's forward half). The weights, clips and window starts are
those of the kernel (``_footprint._deposit``, ``_project._starts``), so the sum equals the
kernel's to float32 rounding.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax
from jaxtyping import ArrayLike, Float

from lffsi_jax.flow._footprint import _deposit
from lffsi_jax.flow._project import _box, _starts, forward_views
from lffsi_jax.flow._projector import ViewGeometry


def _profile(a, b, n: int, w: int):
    """``(w,)``: the bilinear deposit of ``n`` unit points at ``a·i + b`` on ``w`` cells (one
    axis of the splat of a slice of ones)."""
    c0, f = _deposit(a, b, n, w)
    c0 = c0.astype(jnp.int32)
    return jnp.zeros(w, jnp.float32).at[c0].add(1 - f).at[c0 + 1].add(f)


def _in_view(p, f, start, lead: int, n_view: int):
    """``(K,)`` in-view sums of the profile ``p (w,)`` shifted by the fractions ``f (K,)`` and
    placed at the box rows ``start (K,)``; box row ``b`` is view row ``b - lead``."""
    shifted = (1 - f)[:, None] * jnp.pad(p, (0, 1))[None] + f[:, None] * jnp.pad(p, (1, 0))[None]
    row = start[:, None] + jnp.arange(p.shape[0] + 1)[None] - lead
    return jnp.sum(jnp.where((row >= 0) & (row < n_view), shifted, 0.0), axis=1)


def uniform_sum(geom: ViewGeometry) -> Float[ArrayLike, ""]:
    """``Σ forward_views(geom, ones(vol_shape), geom.disparity)``: the total projected intensity
    of a volume of ones over all ``K`` views (closed form on a separable geometry, else the
    projection itself)."""
    if geom.taps is None:
        return jnp.sum(forward_views(geom, jnp.ones(geom.vol_shape, jnp.float32), geom.disparity))
    nz, ny, nx = geom.vol_shape
    qh, qw = geom.q_shape
    t0, _, s0, _ = _box(geom)

    def slice_sum(z):
        lin, off = geom.linear[z], geom.q_offset[z]
        f, ts, ss = _starts(geom.disparity[:, z], geom)
        n_t, n_s = geom.view_shape
        along_t = _in_view(_profile(lin[1, 1], off[1], ny, qh), f[:, 1], ts, qh + 1 - t0, n_t)
        along_s = _in_view(_profile(lin[0, 0], off[0], nx, qw), f[:, 0], ss, qw + 1 - s0, n_s)
        return jnp.sum(along_t * along_s)

    return jnp.sum(lax.map(slice_sum, jnp.arange(nz)))
