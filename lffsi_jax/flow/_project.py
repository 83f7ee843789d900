"""Matrix-free forward and back projection on a factored :class:`ViewGeometry`.

Forward (voxel-driven), per depth slice ``z``: every voxel is splatted bilinearly onto the
slice's footprint grid ``Q_z`` at ``L_z @ [i, j] + q_offset_z`` (once, shared by all views);
each view then receives ``Q_z`` shifted bilinearly by its disparity ``d_{k,z}``. Back
projection is the exact adjoint (the same weights, gathered), so ``<A x, y> = <x, Aᵀ y>`` to
float precision. The weight of a voxel in a view is the product of two bilinear kernels (a
footprint of ≤ 3×3 view pixels, summing to 1 inside the view). Nothing is stored: slices are
processed one at a time in a ``lax.scan`` (memory: the volume, the views and one slice).

Memory traffic (issue 15.1; the issue-14 kernel is ``benchmarks/mart_reference.py``):

* an axis-aligned splat is a 1-D bilinear resampling along each axis; as dense products with
  the interpolation matrices it costs ``O(nx·Wq·ny + Hq·ny·Wq)`` flops per slice (1.8 Tflop per
  paper-size iteration), so large slices use block-banded products (blocks of ``_BLOCK``
  footprint cells times the ``L`` voxel columns that reach them, ``ViewGeometry.taps``) and the
  adjoint a 2-tap gather per voxel and axis; small slices keep the dense products;
* the canvases (a view padded by a footprint on each side, so any shift fits) are cut to the
  box the fitted disparities reach (``ViewGeometry.canvas_box``): at the paper's size 10× less
  memory, so a block's canvases stay in cache; each view's canvas window is read and written
  once per slice (one fused 4-tap update), the view loop unrolled for blocks of ≤ UNROLL;
* ``forward_views`` of many views (initialisation, exact error) walks over chunks of views,
  so the canvases in memory stay within ``CANVAS_BYTES``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float

from lffsi_jax.flow._projector import ViewGeometry, _canvas_shape, canvas_box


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


def _span(n: int, taps: int) -> int:
    """Columns ``L`` of one block of ``_resample``."""
    return min(n, int(np.ceil((_BLOCK + 2) * (taps - 1) / 2)) + 3)


def _banded(shape, taps) -> bool:
    """Block-banded products pay (``L`` at most half the voxels on both axes); else dense."""
    return taps is not None and all(
        2 * _span(n, t) <= n for n, t in zip(shape[::-1], taps, strict=True)
    )


def _splat(e, lin, off, q_shape, taps):
    """Slice ``(ny, nx)`` → footprint grid ``q_shape`` (bilinear deposit)."""
    if taps is not None and not _banded(e.shape, taps):  # small slices: two small dense products
        tx, ty = _axis_matrices(lin, off, *e.shape, q_shape)
        return ty @ (e @ tx.T)
    if taps is not None:  # axis-aligned: along x, then along y, block-banded products
        x = _resample(e, lin[0, 0], off[0], q_shape[1], taps[0])  # (ny, Wq)
        return _resample(x.T, lin[1, 1], off[1], q_shape[0], taps[1]).T
    idx, wts = _bilinear(*_coords(lin, off, *e.shape), q_shape)
    out = jnp.zeros(q_shape[0] * q_shape[1], e.dtype).at[idx.ravel()].add((wts * e[None]).ravel())
    return out.reshape(q_shape)


def _gather(q, lin, off, ny, nx, taps):
    """Adjoint of ``_splat``: footprint grid → slice ``(ny, nx)``."""
    if taps is not None and not _banded((ny, nx), taps):
        tx, ty = _axis_matrices(lin, off, ny, nx, q.shape)
        return (ty.T @ q) @ tx
    if taps is not None:  # two taps per voxel along y, then along x
        c0, f = _deposit(lin[1, 1], off[1], ny, q.shape[0])
        c0 = c0.astype(jnp.int32)
        z = (1 - f)[:, None] * jnp.take(q, c0, axis=0) + f[:, None] * jnp.take(q, c0 + 1, axis=0)
        c0, f = _deposit(lin[0, 0], off[0], nx, q.shape[1])
        c0 = c0.astype(jnp.int32)
        return (1 - f)[None, :] * jnp.take(z, c0, axis=1) + f[None, :] * jnp.take(z, c0 + 1, axis=1)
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


def _weights(f):
    """The four bilinear shift weights ``(1-fy)(1-fx), (1-fy)fx, fy(1-fx), fy·fx``."""
    fx, fy = f[..., 0], f[..., 1]
    return (1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx


def _taps(w, get):
    """``w[0]·get(1, 1) + w[1]·get(1, 0) + w[2]·get(0, 1) + w[3]·get(0, 0)`` for the weights
    ``w = _weights(f)`` of a bilinear shift: four taps, each one ``dynamic_slice`` of its own
    (XLA:CPU fuses those into one vectorised pass; static slices of one dynamic slice are not
    vectorised)."""
    return w[0] * get(1, 1) + w[1] * get(1, 0) + w[2] * get(0, 1) + w[3] * get(0, 0)


def _plan(disparity, geom):
    """Per slice and view, the shift weights ``(nz, B, 4)`` and box window starts
    ``(nz, B, 2)`` int32 of ``disparity (B, nz, 2)``, computed once outside the slice loop."""
    f, ts, ss = jax.vmap(lambda d: _starts(d, geom))(jnp.swapaxes(disparity, 0, 1))
    return jnp.stack(_weights(f), axis=-1), jnp.stack([ts, ss], axis=-1).astype(jnp.int32)


def _box(geom: ViewGeometry):
    ch, cw = _canvas_shape(geom.q_shape, geom.view_shape)
    return geom.canvas_box if geom.canvas_box is not None else (0, ch, 0, cw)


def check_box(geom: ViewGeometry) -> None:
    """ValueError when the (concrete) disparities reach beyond the geometry's static canvas
    box, i.e. the disparity was changed after ``fit_geometry`` (rebuild the geometry)."""
    if geom.canvas_box is None or isinstance(geom.disparity, jax.core.Tracer):
        return
    t0, t1, s0, s1 = canvas_box(np.asarray(geom.disparity), geom.q_shape, geom.view_shape, margin=0)
    b = geom.canvas_box
    if t0 < b[0] or t1 > b[1] or s0 < b[2] or s1 > b[3]:
        raise ValueError(
            "the geometry's disparities moved beyond the canvas box fit_geometry computed; "
            "rebuild the geometry with fit_geometry (or dataclasses.replace(canvas_box=None))"
        )


def _views_to_box(views, geom):
    """Views ``(B, n_t, n_s)`` → their padded canvases cut to the box (static pads / crops)."""
    t0, t1, s0, s1 = _box(geom)
    lo_t, lo_s = geom.q_shape[0] + 1 - t0, geom.q_shape[1] + 1 - s0
    cfg = (
        (0, 0, 0),
        (lo_t, t1 - t0 - geom.view_shape[0] - lo_t, 0),
        (lo_s, s1 - s0 - geom.view_shape[1] - lo_s, 0),
    )
    return lax.pad(views, jnp.zeros((), views.dtype), cfg)


def _box_to_views(canvases, geom):
    """Inverse of ``_views_to_box``: box canvases → views (zero where the box does not reach)."""
    t0, t1, s0, s1 = _box(geom)
    lo_t, lo_s = t0 - geom.q_shape[0] - 1, s0 - geom.q_shape[1] - 1
    cfg = (
        (0, 0, 0),
        (lo_t, geom.view_shape[0] - (t1 - t0) - lo_t, 0),
        (lo_s, geom.view_shape[1] - (s1 - s0) - lo_s, 0),
    )
    return lax.pad(canvases, jnp.zeros((), canvases.dtype), cfg)


def _starts(d, geom):
    """Fractions ``(B, 2)`` and canvas-box window starts of the views' disparities ``d (B, 2)``."""
    t0, t1, s0, s1 = _box(geom)
    qh, qw = geom.q_shape
    f, (t, s) = jax.vmap(lambda dk: _split(dk, geom.q_shape, geom.view_shape))(d)
    return f, jnp.clip(t - t0, 0, t1 - t0 - qh - 1), jnp.clip(s - s0, 0, s1 - s0 - qw - 1)


CANVAS_BYTES = 1 << 29  # canvases of views projected together in forward_views (512 MiB)
MAX_VIEWS = 27  # views per pass at most (the per-view updates are unrolled in the slice loop)


def _passes(n_views: int, canvas_px: int) -> tuple[int, int]:
    """(passes, views per pass) of ``forward_views``: canvases within CANVAS_BYTES, ≤ MAX_VIEWS
    views per pass, as few passes as that allows (the last padded with copies of a view)."""
    most = max(1, min(MAX_VIEWS, CANVAS_BYTES // (4 * canvas_px)))
    n = -(-n_views // most)
    return n, -(-n_views // n)


def _shift(qp, w):
    """``q`` (padded by one cell: ``qp``) shifted bilinearly with the weights ``w`` (4,) of
    ``_weights``: ``(Hq + 1, Wq + 1)``, four taps of one buffer in one fused pass."""
    return w[0] * qp[1:, 1:] + w[1] * qp[1:, :-1] + w[2] * qp[:-1, 1:] + w[3] * qp[:-1, :-1]


def _forward_block(geom: ViewGeometry, volume, disparity):
    """Views ``(B, n_t, n_s)``: per slice one padded footprint, and each view's canvas window
    read and written once in place (one fused 4-tap update per view). Software-pipelined: step
    ``i`` shifts the footprint of slice ``i - 1`` (a loop carry, so XLA materialises it once
    instead of fusing the splat into every view's update) and splats slice ``i``."""
    qh, qw = geom.q_shape
    t0, t1, s0, s1 = _box(geom)
    nz = geom.vol_shape[0]
    n_b = disparity.shape[0]
    wts, st = _plan(disparity, geom)

    def step(carry, i):
        canvases, qp = carry
        p = jnp.maximum(i - 1, 0)
        w = jnp.where(i > 0, wts[p], 0.0)  # step 0 has no footprint yet: adds zeros

        def place(k, canvases):  # un-batched dynamic slices stay in place (no scatter)
            start = (k, st[p, k, 0], st[p, k, 1])
            cur = lax.dynamic_slice(canvases, start, (1, qh + 1, qw + 1))
            return lax.dynamic_update_slice(canvases, cur + _shift(qp, w[k])[None], start)

        canvases = lax.fori_loop(0, n_b, place, canvases, unroll=True)
        j = jnp.minimum(i, nz - 1)
        e = lax.dynamic_index_in_dim(volume, j, keepdims=False)
        return (
            canvases,
            jnp.pad(_splat(e, geom.linear[j], geom.q_offset[j], geom.q_shape, geom.taps), 1),
        ), None

    c0 = jnp.zeros((n_b, t1 - t0, s1 - s0), volume.dtype)
    qp0 = jnp.zeros((qh + 2, qw + 2), volume.dtype)
    (canvases, _), _ = lax.scan(step, (c0, qp0), jnp.arange(nz + 1))
    return _box_to_views(canvases, geom)


def forward_views(geom: ViewGeometry, volume, disparity) -> Float[Array, "B n_t n_s"]:
    """Projection of ``volume (nz, ny, nx)`` into the views with ``disparity (B, nz, 2)``."""
    n_b = disparity.shape[0]
    t0, t1, s0, s1 = _box(geom)
    n, c = _passes(n_b, (t1 - t0) * (s1 - s0))
    if n == 1:
        return _forward_block(geom, volume, disparity)
    d = jnp.concatenate([disparity, jnp.repeat(disparity[-1:], n * c - n_b, axis=0)])
    out = lax.map(lambda dc: _forward_block(geom, volume, dc), d.reshape(n, c, *d.shape[1:]))
    return out.reshape(n * c, *geom.view_shape)[:n_b]


def _back_block(geom: ViewGeometry, views, disparity, fn=None, volume=None):
    """``Σ_views Aᵀ`` per slice, ``(nz, ny, nx)`` (or ``fn(volume_slice, back_slice)``): the
    windows' four taps read straight from the box canvases and summed into one footprint,
    which the next loop step gathers onto its slice (software-pipelined: the footprint is a
    loop carry, so XLA materialises it once instead of re-summing it for each voxel's taps)."""
    qh, qw = geom.q_shape
    nz, ny, nx = geom.vol_shape
    canvases = _views_to_box(views, geom)

    wts, st = _plan(disparity, geom)

    def footprint(i):
        g = jnp.zeros(geom.q_shape, views.dtype)
        for k in range(views.shape[0]):  # the adjoint of the forward taps: offsets (1 - i, 1 - j)
            t, s = st[i, k, 0] + 1, st[i, k, 1] + 1
            g = g + _taps(
                wts[i, k],
                lambda a, b, k=k, t=t, s=s: lax.dynamic_slice(
                    canvases[k], (t - a, s - b), (qh, qw)
                ),
            )
        return g

    def step(carry, i):  # gathers slice i - 1, sums the footprint of slice i
        vol, g = carry
        p = jnp.maximum(i - 1, 0)
        e = lax.dynamic_index_in_dim(vol, p, keepdims=False)
        b = _gather(g, geom.linear[p], geom.q_offset[p], ny, nx, geom.taps)
        new = jnp.where(i > 0, b if fn is None else fn(e, b), e)
        vol = lax.dynamic_update_index_in_dim(vol, new, p, 0)
        return (vol, footprint(jnp.minimum(i, nz - 1))), None

    vol = jnp.zeros(geom.vol_shape, views.dtype) if volume is None else volume
    (vol, _), _ = lax.scan(step, (vol, jnp.zeros(geom.q_shape, views.dtype)), jnp.arange(nz + 1))
    return vol


def back_slices(geom: ViewGeometry, views, disparity, fn=None, volume=None):
    """Adjoint of ``forward_views`` summed over the ``B`` views; with ``fn`` and ``volume``,
    returns ``fn(volume_slice, back_slice)`` per slice instead (fused updates)."""
    n_b = views.shape[0]
    n, c = _passes(n_b, int(np.prod(_box_shape(geom))))
    if n == 1:
        return _back_block(geom, views, disparity, fn, volume)
    pad = n * c - n_b  # zero views add nothing
    v = jnp.concatenate([views, jnp.zeros((pad, *views.shape[1:]), views.dtype)])
    d = jnp.concatenate([disparity, jnp.repeat(disparity[-1:], pad, axis=0)])
    b, _ = lax.scan(
        lambda acc, xs: (acc + _back_block(geom, *xs), None),
        jnp.zeros(geom.vol_shape, views.dtype),
        (v.reshape(n, c, *v.shape[1:]), d.reshape(n, c, *d.shape[1:])),
    )
    return b if fn is None else fn(volume, b)


def _box_shape(geom):
    t0, t1, s0, s1 = _box(geom)
    return t1 - t0, s1 - s0


def forward_project(
    geom: ViewGeometry, volume: Float[Array, "nz ny nx"]
) -> Float[Array, "K n_t n_s"]:
    """All perspective views ``P_{u,v}[t, s]`` of ``volume`` (intensity per voxel)."""
    if volume.shape != geom.vol_shape:
        raise ValueError(
            f"volume shape {volume.shape} does not match the geometry's {geom.vol_shape}"
        )
    check_box(geom)
    return _forward_project(geom, volume)


@eqx.filter_jit
def _forward_project(geom: ViewGeometry, volume):
    return forward_views(geom, volume.astype(jnp.float32), geom.disparity)


def back_project(geom: ViewGeometry, views: Float[Array, "K n_t n_s"]) -> Float[Array, "nz ny nx"]:
    """Exact adjoint of ``forward_project``: views → volume."""
    if views.shape != (geom.n_views, *geom.view_shape):
        raise ValueError(
            f"views shape {views.shape} must be (K, n_t, n_s) = {(geom.n_views, *geom.view_shape)}"
        )
    check_box(geom)
    return _back_project(geom, views)


@eqx.filter_jit
def _back_project(geom: ViewGeometry, views):
    return back_slices(geom, views.astype(jnp.float32), geom.disparity)
