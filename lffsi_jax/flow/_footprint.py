"""Voxel slice ↔ footprint grid: the bilinear splat of one depth slice onto its footprint grid
``Q_z`` (at ``L_z @ [i, j] + q_offset_z``) and its exact adjoint, the gather (issue 15.1).

An axis-aligned splat (``ViewGeometry.taps`` set) is a 1-D bilinear resampling along each axis;
as dense products with the interpolation matrices it costs ``O(nx·Wq·ny + Hq·ny·Wq)`` flops per
slice (1.8 Tflop per paper-size iteration), so large slices use block-banded products (blocks of
``_BLOCK`` footprint cells times the ``L`` voxel columns that reach them) and the adjoint
block-banded products the other way (blocks of ``_BLOCK`` voxels times the cells they read);
small slices keep the dense products; a rotated lattice uses a scatter (splat) and a 4-tap
gather.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax


def _coords(lin, off, ny, nx):
    i = jnp.arange(nx, dtype=jnp.float32)[None, :]
    j = jnp.arange(ny, dtype=jnp.float32)[:, None]
    qs = lin[0, 0] * i + lin[0, 1] * j + off[0]
    qt = lin[1, 0] * i + lin[1, 1] * j + off[1]
    return qs, qt


def _bilinear(qs, qt, q_shape):
    h, w = q_shape
    qs, qt = jnp.clip(qs, 0.0, w - 1.0), jnp.clip(qt, 0.0, h - 1.0)  # weights in [0, 1]
    x0 = jnp.clip(jnp.floor(qs), 0, w - 2)
    y0 = jnp.clip(jnp.floor(qt), 0, h - 2)
    fx, fy = qs - x0, qt - y0
    base = (y0 * w + x0).astype(jnp.int32)
    idx = jnp.stack([base, base + 1, base + w, base + w + 1])
    wts = jnp.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx])
    return idx, wts


def _deposit(a, b, n, w, i=None):
    """Footprint cell ``c0`` (float) and fraction ``f`` of the points ``a·i + b`` (default every
    ``i < n``) on a grid of ``w`` cells, clipped as the issue-14 interpolation matrices."""
    i = jnp.arange(n, dtype=jnp.float32) if i is None else i
    c = jnp.clip(a * i + b, 0.0, w - 1.0)
    c0 = jnp.clip(jnp.floor(c), 0, w - 2)
    return c0, c - c0


def _interp_matrix(c, n_out):
    """``(n_out, len(c))`` bilinear deposit weights of points at coordinates ``c`` (clipped)."""
    c = jnp.clip(c, 0.0, n_out - 1.0)
    c0 = jnp.clip(jnp.floor(c), 0, n_out - 2)
    f = c - c0
    rows = jnp.arange(n_out, dtype=c.dtype)[:, None]
    return jnp.where(rows == c0[None, :], 1 - f[None, :], 0.0) + jnp.where(
        rows == c0[None, :] + 1, f[None, :], 0.0
    )


def _axis_matrices(lin, off, ny, nx, q_shape):
    tx = _interp_matrix(
        lin[0, 0] * jnp.arange(nx, dtype=jnp.float32) + off[0], q_shape[1]
    )  # (Wq, nx)
    ty = _interp_matrix(
        lin[1, 1] * jnp.arange(ny, dtype=jnp.float32) + off[1], q_shape[0]
    )  # (Hq, ny)
    return tx, ty


_BLOCK = 16  # footprint cells per block of the separable splat's banded matrix products


def _resample(x, a, b, w, taps):
    """Bilinear deposit of the columns of ``x (m, n)`` at ``a·i + b`` onto ``w`` cells:
    ``(m, w)``, as the dense product with the interpolation matrix, but block-banded: each block
    of ``_BLOCK`` cells takes the ``L`` columns that can reach it (a window from ``taps``, the
    most points per cell) — one batched product of ``(m, L) @ (L, _BLOCK)`` blocks."""
    m, n = x.shape
    nb = -(-w // _BLOCK)
    span = _span(n, taps)
    first = jnp.arange(nb, dtype=jnp.float32) * _BLOCK
    ends = jnp.stack([(first - b) / a, (first + _BLOCK - 1 - b) / a])
    lo = jnp.clip(jnp.floor(jnp.min(ends, axis=0) - 1.0 / jnp.abs(a) - 0.01), 0, n - span).astype(
        jnp.int32
    )
    i = (lo[:, None] + jnp.arange(span, dtype=jnp.int32)[None, :]).astype(jnp.float32)  # (nb, L)
    c0, f = _deposit(a, b, n, w, i)
    c = (
        first[:, None, None] + jnp.arange(_BLOCK, dtype=jnp.float32)[None, None, :]
    )  # (nb, 1, BLOCK)
    wts = jnp.where(c0[..., None] == c, (1 - f)[..., None], 0.0) + jnp.where(
        c0[..., None] + 1 == c, f[..., None], 0.0
    )
    slabs = jax.vmap(lambda s: lax.dynamic_slice_in_dim(x, s, span, axis=1))(lo)  # (nb, m, L)
    out = jnp.einsum("kml,klc->mkc", slabs, wts).reshape(m, nb * _BLOCK)
    return out[:, :w]


def _sample(q, a, b, n):
    """Adjoint of ``_resample``: voxel ``i < n`` reads the columns of ``q (m, w)`` at
    ``a·i + b`` (2 taps), ``(m, n)``, as block-banded products: each block of ``_BLOCK`` voxels
    reads the ``L`` cells it reaches, one batched product of ``(m, L) @ (L, _BLOCK)`` blocks
    (1.1–1.4× faster than XLA:CPU's scalar gather, measured). ``L`` comes from ``|a| ≤
    (w − 2)/(n − 1)``: ``fit_geometry``'s footprint grid spans ``|L|·(n − 1) + 2`` cells."""
    m, w = q.shape
    nb = -(-n // _BLOCK)
    span = min(w, int(np.ceil((_BLOCK - 1) * (w - 2) / max(n - 1, 1))) + 3)
    i = jnp.arange(nb * _BLOCK, dtype=jnp.float32).reshape(nb, _BLOCK)
    c0, f = _deposit(a, b, n, w, i)  # (nb, BLOCK); voxels ≥ n are cut below
    lo = jnp.clip(jnp.min(c0, axis=1), 0, w - span).astype(jnp.int32)
    cells = lo[:, None, None] + jnp.arange(span, dtype=jnp.int32)[None, :, None]  # (nb, L, 1)
    c0 = c0.astype(jnp.int32)[:, None, :]
    wts = jnp.where(cells == c0, (1 - f)[:, None, :], 0.0) + jnp.where(
        cells == c0 + 1, f[:, None, :], 0.0
    )
    slabs = jax.vmap(lambda s: lax.dynamic_slice_in_dim(q, s, span, axis=1))(lo)  # (nb, m, L)
    return jnp.einsum("kml,klv->mkv", slabs, wts).reshape(m, nb * _BLOCK)[:, :n]


def _span(n: int, taps: int) -> int:
    """Columns ``L`` of one block of ``_resample``."""
    return min(n, int(np.ceil((_BLOCK + 2) * (taps - 1) / 2)) + 3)


def banded(shape, taps) -> bool:
    """Block-banded products pay (``L`` at most half the voxels on both axes); else dense."""
    return taps is not None and all(
        2 * _span(n, t) <= n for n, t in zip(shape[::-1], taps, strict=True)
    )


def splat(e, lin, off, q_shape, taps):
    """Slice ``(ny, nx)`` → footprint grid ``q_shape`` (bilinear deposit)."""
    if taps is not None and not banded(e.shape, taps):  # small slices: two small dense products
        tx, ty = _axis_matrices(lin, off, *e.shape, q_shape)
        return ty @ (e @ tx.T)
    if taps is not None:  # axis-aligned: along x, then along y, block-banded products
        x = _resample(e, lin[0, 0], off[0], q_shape[1], taps[0])  # (ny, Wq)
        return _resample(x.T, lin[1, 1], off[1], q_shape[0], taps[1]).T
    idx, wts = _bilinear(*_coords(lin, off, *e.shape), q_shape)
    out = jnp.zeros(q_shape[0] * q_shape[1], e.dtype).at[idx.ravel()].add((wts * e[None]).ravel())
    return out.reshape(q_shape)


def gather(q, lin, off, ny, nx, taps):
    """Adjoint of ``_splat``: footprint grid → slice ``(ny, nx)``."""
    if taps is not None and not banded((ny, nx), taps):
        tx, ty = _axis_matrices(lin, off, ny, nx, q.shape)
        return (ty.T @ q) @ tx
    if taps is not None:  # two taps per voxel along y, then along x, block-banded
        z = _sample(q.T, lin[1, 1], off[1], ny).T  # (ny, Wq)
        return _sample(z, lin[0, 0], off[0], nx)
    idx, wts = _bilinear(*_coords(lin, off, ny, nx), q.shape)
    return jnp.sum(wts * q.ravel()[idx], axis=0)
