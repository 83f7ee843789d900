"""Today's (issue 14) MART kernel, frozen as the reference for the faster one in
``lffsi_jax/flow/_project.py`` (issue 15.1): dense separable splat matrices, four padded copies
per view shift, a ``fori_loop`` over the views of a block. ``reference_mart`` is ``flow.mart``
with this kernel (uniform or given start, no view blur). Used by ``benchmarks/tomo.py`` and
``tests/test_flow_mart_kernel.py``; not part of the package.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import lax

from lffsi_jax.flow import ViewGeometry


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


def _splat(e, lin, off, q_shape, separable):
    """Slice ``(ny, nx)`` → footprint grid ``q_shape`` (bilinear deposit)."""
    if separable:  # axis-aligned map: Q = T_y E T_xᵀ, two small dense products, no scatter
        tx, ty = _axis_matrices(lin, off, *e.shape, q_shape)
        return ty @ (e @ tx.T)
    idx, wts = _bilinear(*_coords(lin, off, *e.shape), q_shape)
    out = jnp.zeros(q_shape[0] * q_shape[1], e.dtype).at[idx.ravel()].add((wts * e[None]).ravel())
    return out.reshape(q_shape)


def _gather(q, lin, off, ny, nx, separable):
    """Adjoint of ``_splat``: footprint grid → slice ``(ny, nx)``."""
    if separable:
        tx, ty = _axis_matrices(lin, off, ny, nx, q.shape)
        return (ty.T @ q) @ tx
    idx, wts = _bilinear(*_coords(lin, off, ny, nx), q.shape)
    return jnp.sum(wts * q.ravel()[idx], axis=0)


def _split(d, q_shape, view_shape):
    n = jnp.floor(d)
    f = d - n
    h, w = q_shape
    start = (
        jnp.clip(n[1] + h + 1, 0, view_shape[0] + h + 1).astype(jnp.int32),
        jnp.clip(n[0] + w + 1, 0, view_shape[1] + w + 1).astype(jnp.int32),
    )
    return f, start


def _shift(q, f):
    fx, fy = f[0], f[1]
    p = lambda a, b: jnp.pad(q, (a, b))  # noqa: E731
    return (
        (1 - fy) * (1 - fx) * p((0, 1), (0, 1))
        + (1 - fy) * fx * p((0, 1), (1, 0))
        + fy * (1 - fx) * p((1, 0), (0, 1))
        + fy * fx * p((1, 0), (1, 0))
    )


def _shift_t(r, f):
    fx, fy = f[0], f[1]
    return (
        (1 - fy) * (1 - fx) * r[:-1, :-1]
        + (1 - fy) * fx * r[:-1, 1:]
        + fy * (1 - fx) * r[1:, :-1]
        + fy * fx * r[1:, 1:]
    )


def _canvas_shape(q_shape, view_shape):
    return view_shape[0] + 2 * q_shape[0] + 2, view_shape[1] + 2 * q_shape[1] + 2


def forward_views(geom: ViewGeometry, volume, disparity) -> Float[Array, "B n_t n_s"]:
    """Projection of ``volume (nz, ny, nx)`` into the views with ``disparity (B, nz, 2)``."""
    qh, qw = geom.q_shape
    nt, ns = geom.view_shape
    ch, cw = _canvas_shape(geom.q_shape, geom.view_shape)
    n_b = disparity.shape[0]

    def step(canvases, xs):
        e, lin, off, d = xs
        q = _splat(e, lin, off, geom.q_shape, geom.separable)

        def place(k, canvases):  # un-batched dynamic slices stay in place (no scatter)
            f, (t0, s0) = _split(d[k], geom.q_shape, geom.view_shape)
            start = (k, t0, s0)
            cur = lax.dynamic_slice(canvases, start, (1, qh + 1, qw + 1))
            return lax.dynamic_update_slice(canvases, cur + _shift(q, f)[None], start)

        return lax.fori_loop(0, n_b, place, canvases), None

    c0 = jnp.zeros((n_b, ch, cw), volume.dtype)
    xs = (volume, geom.linear, geom.q_offset, jnp.swapaxes(disparity, 0, 1))
    canvases, _ = lax.scan(step, c0, xs)
    return canvases[:, qh + 1 : qh + 1 + nt, qw + 1 : qw + 1 + ns]


def _pad_views(views, geom):
    qh, qw = geom.q_shape
    return jnp.pad(views, ((0, 0), (qh + 1, qh + 1), (qw + 1, qw + 1)))


def back_slices(geom: ViewGeometry, views, disparity, fn=None, volume=None):
    """Adjoint of ``forward_views`` summed over the ``B`` views; with ``fn`` and ``volume``,
    returns ``fn(volume_slice, back_slice)`` per slice instead (fused updates)."""
    qh, qw = geom.q_shape
    nz, ny, nx = geom.vol_shape
    canvases = _pad_views(views, geom)

    def step(_, xs):
        lin, off, d, e = xs

        def take(k, g):
            f, (t0, s0) = _split(d[k], geom.q_shape, geom.view_shape)
            r = lax.dynamic_slice(canvases, (k, t0, s0), (1, qh + 1, qw + 1))[0]
            return g + _shift_t(r, f)

        g = lax.fori_loop(0, views.shape[0], take, jnp.zeros(geom.q_shape, views.dtype))
        b = _gather(g, lin, off, ny, nx, geom.separable)
        return None, (b if fn is None else fn(e, b))

    vol = jnp.zeros((nz, 1, 1), views.dtype) if volume is None else volume
    _, out = lax.scan(step, None, (geom.linear, geom.q_offset, jnp.swapaxes(disparity, 0, 1), vol))
    return out


@eqx.filter_jit
def reference_mart(
    geom: ViewGeometry,
    views,
    iterations: int,
    views_per_block: int,
    relaxation=0.8,
    eps=1e-6,
    init=None,
):
    """Issue-14 ``flow.mart(..., init="uniform")`` (or a given start) on this kernel; returns
    ``(volume, error)`` with the error accumulated over the blocks of each sweep."""
    views = views.astype(jnp.float32)
    if init is None:
        e0 = jnp.ones(geom.vol_shape, jnp.float32)
        e0 = e0 * (
            jnp.sum(views) / jnp.maximum(jnp.sum(forward_views(geom, e0, geom.disparity)), 1e-30)
        )
    else:
        e0 = init.astype(jnp.float32)
    k = geom.n_views
    n_blocks = k // views_per_block
    order = jnp.arange(k).reshape(views_per_block, n_blocks).T
    blk_views, blk_disp = views[order], geom.disparity[order]
    e_abs = eps * jnp.mean(views)
    norm = jnp.sum(views**2)
    mu = relaxation / views_per_block

    def block(carry, xs):
        e, sq = carry
        img, d = xs
        proj = forward_views(geom, e, d)
        logr = jnp.log((img + e_abs) / (proj + e_abs))
        e = back_slices(geom, logr, d, fn=lambda v, b: v * jnp.exp(mu * b), volume=e)
        return (e, sq + jnp.sum((proj - img) ** 2)), None

    def sweep(e, _):
        (e, sq), _ = lax.scan(block, (e, jnp.zeros((), jnp.float32)), (blk_views, blk_disp))
        return e, jnp.sqrt(sq / norm)

    return lax.scan(sweep, e0, None, length=iterations)
