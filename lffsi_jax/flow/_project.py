"""Matrix-free forward and back projection on a factored :class:`ViewGeometry`.

Forward (voxel-driven), per depth slice ``z``: every voxel is splatted bilinearly onto the
slice's footprint grid ``Q_z`` at ``L_z @ [i, j] + q_offset_z`` (once, shared by all views);
each view then receives ``Q_z`` shifted bilinearly by its disparity ``d_{k,z}``. Back
projection is the exact adjoint (the same weights, gathered), so ``<A x, y> = <x, Aᵀ y>`` to
float precision. The weight of a voxel in a view is the product of two bilinear kernels (a
footprint of ≤ 3×3 view pixels, summing to 1 inside the view). Nothing is stored: slices are
processed one at a time in a ``lax.scan`` (memory: the volume, the views and one slice).

Memory traffic (issue 15.1; the issue-14 kernel is ``benchmarks/mart_reference.py``; the
splat and its adjoint are in ``_footprint.py``):

* the canvases (a view padded by a footprint on each side, so any shift fits) are cut to the
  box the fitted disparities reach (``ViewGeometry.canvas_box``): at the paper's size 10× less
  memory, so a block's canvases stay in cache;
* forward: each view's canvas window is read and written once per slice, in place (one fused
  4-tap update of the shared padded footprint), the view loop unrolled;
* back: each view's four taps are separate ``dynamic_slice`` reads of its canvas (XLA:CPU
  vectorises those; static slices of one dynamic slice it does not), summed over the block's
  views into one footprint per slice;
* both slice loops are software-pipelined: the footprint of slice ``z`` is a loop carry that
  step ``z + 1`` consumes, so XLA materialises it once instead of fusing the splat (forward) or
  the view sum (back) into each of its consumers' elements;
* many views (initialisation, exact error, ``back_project``) go in passes of ≤ ``MAX_VIEWS``
  views whose canvases stay within ``CANVAS_BYTES``;
* a small geometry with a batched plan (``ViewGeometry.plan``, set by ``fit_geometry``) runs all
  slices of a block at once instead (``_batched.py``), with the same weights, on a volume held
  in the plan's de-interleaved layout (``layout=True``: the caller holds it so, as MART does).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import ArrayLike, Float

from lffsi_jax.flow import _batched as batched
from lffsi_jax.flow._footprint import gather, splat
from lffsi_jax.flow._projector import ViewGeometry, _canvas_shape, canvas_box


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


def _fractions(disparity, geom):
    """Per slice and view, the shift fractions ``(nz, B, 2)`` and box window starts
    ``(nz, B, 2)`` int32 of ``disparity (B, nz, 2)``."""
    f, ts, ss = jax.vmap(lambda d: _starts(d, geom))(jnp.swapaxes(disparity, 0, 1))
    return f, jnp.stack([ts, ss], axis=-1).astype(jnp.int32)


def _plan(disparity, geom):
    """Per slice and view, the shift weights ``(nz, B, 4)`` and box window starts
    ``(nz, B, 2)`` int32 of ``disparity (B, nz, 2)``, computed once outside the slice loop."""
    f, st = _fractions(disparity, geom)
    return jnp.stack(_weights(f), axis=-1), st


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
    batched.check_plan(geom, b)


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
            jnp.pad(splat(e, geom.linear[j], geom.q_offset[j], geom.q_shape, geom.taps), 1),
        ), None

    c0 = jnp.zeros((n_b, t1 - t0, s1 - s0), volume.dtype)
    qp0 = jnp.zeros((qh + 2, qw + 2), volume.dtype)
    (canvases, _), _ = lax.scan(step, (c0, qp0), jnp.arange(nz + 1))
    return _box_to_views(canvases, geom)


def _forward_batched(geom: ViewGeometry, volume, disparity):
    """``_forward_block`` on the batched path (``_batched.py``): a few large fusions."""
    f, st = _fractions(disparity, geom)
    return _box_to_views(batched.forward_block(geom, volume, f, st, _box_shape(geom)), geom)


def _view_px(geom: ViewGeometry) -> int:
    """Elements held per view of a pass: the box canvas, or the batched path's shift taps."""
    px = int(np.prod(_box_shape(geom)))
    if geom.plan is None:
        return px
    return max(px, geom.plan.shift[0] * geom.plan.shift[1] * geom.q_shape[0] * geom.q_shape[1])


def forward_views(
    geom: ViewGeometry, volume, disparity, layout: bool = False
) -> Float[ArrayLike, "B n_t n_s"]:
    """Projection of ``volume (nz, ny, nx)`` into the views with ``disparity (B, nz, 2)``
    (``layout``: the volume is held in the batched plan's layout, ``_batched.to_layout``)."""
    n_b = disparity.shape[0]
    block = _forward_block if geom.plan is None else _forward_batched
    if geom.plan is not None and not layout:
        volume = batched.to_layout(geom, volume)
    n, c = _passes(n_b, _view_px(geom))
    if n == 1:
        return block(geom, volume, disparity)
    d = jnp.concatenate([disparity, jnp.repeat(disparity[-1:], n * c - n_b, axis=0)])
    out = lax.map(lambda dc: block(geom, volume, dc), d.reshape(n, c, *d.shape[1:]))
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
        b = gather(g, geom.linear[p], geom.q_offset[p], ny, nx, geom.taps)
        new = jnp.where(i > 0, b if fn is None else fn(e, b), e)
        vol = lax.dynamic_update_index_in_dim(vol, new, p, 0)
        return (vol, footprint(jnp.minimum(i, nz - 1))), None

    vol = jnp.zeros(geom.vol_shape, views.dtype) if volume is None else volume
    (vol, _), _ = lax.scan(step, (vol, jnp.zeros(geom.q_shape, views.dtype)), jnp.arange(nz + 1))
    return vol


def _back_batched(geom: ViewGeometry, views, disparity, fn=None, volume=None):
    """``_back_block`` on the batched path (``_batched.py``): a few large fusions."""
    f, st = _fractions(disparity, geom)
    b = batched.back_block(geom, _views_to_box(views, geom), f, st)
    return b if fn is None else fn(volume, b)


def back_slices(geom: ViewGeometry, views, disparity, fn=None, volume=None, layout=False):
    """Adjoint of ``forward_views`` summed over the ``B`` views; with ``fn`` and ``volume``,
    returns ``fn(volume_slice, back_slice)`` per slice instead (fused updates). ``layout``:
    ``volume`` and the result are held in the batched plan's layout (``_batched.to_layout``)."""
    if geom.plan is not None and not layout:
        if volume is not None:
            volume = batched.to_layout(geom, volume)
        out = back_slices(geom, views, disparity, fn, volume, layout=True)
        return batched.from_layout(geom, out)
    n_b = views.shape[0]
    block = _back_block if geom.plan is None else _back_batched
    n, c = _passes(n_b, _view_px(geom))
    if n == 1:
        return block(geom, views, disparity, fn, volume)
    pad = n * c - n_b  # zero views add nothing
    v = jnp.concatenate([views, jnp.zeros((pad, *views.shape[1:]), views.dtype)])
    d = jnp.concatenate([disparity, jnp.repeat(disparity[-1:], pad, axis=0)])
    shape = geom.vol_shape if geom.plan is None else batched.layout_shape(geom)
    b, _ = lax.scan(
        lambda acc, xs: (acc + block(geom, *xs), None),
        jnp.zeros(shape, views.dtype),
        (v.reshape(n, c, *v.shape[1:]), d.reshape(n, c, *d.shape[1:])),
    )
    return b if fn is None else fn(volume, b)


def _box_shape(geom):
    t0, t1, s0, s1 = _box(geom)
    return t1 - t0, s1 - s0


def forward_project(
    geom: ViewGeometry, volume: Float[ArrayLike, "nz ny nx"]
) -> Float[ArrayLike, "K n_t n_s"]:
    """All perspective views ``P_{u,v}[t, s]`` of ``volume`` (intensity per voxel)."""
    if volume.shape != geom.vol_shape:
        raise ValueError(
            f"volume shape {volume.shape} does not match the geometry's {geom.vol_shape}"
        )
    check_box(geom)
    return _forward_project(batched.prepared(geom), volume)


@eqx.filter_jit
def _forward_project(geom: ViewGeometry, volume):
    return forward_views(geom, volume.astype(jnp.float32), geom.disparity)


def back_project(
    geom: ViewGeometry, views: Float[ArrayLike, "K n_t n_s"]
) -> Float[ArrayLike, "nz ny nx"]:
    """Exact adjoint of ``forward_project``: views → volume."""
    if views.shape != (geom.n_views, *geom.view_shape):
        raise ValueError(
            f"views shape {views.shape} must be (K, n_t, n_s) = {(geom.n_views, *geom.view_shape)}"
        )
    check_box(geom)
    return _back_project(batched.prepared(geom), views)


@eqx.filter_jit
def _back_project(geom: ViewGeometry, views):
    return back_slices(geom, views.astype(jnp.float32), geom.disparity)
