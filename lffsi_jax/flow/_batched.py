"""Projection of a small separable geometry as a few large fusions (issue 15.1, sixth and seventh
passes).

The slice loop of ``_project.py`` costs ≈ 25 XLA thunks per (slice, block) step, which at a
small volume (128×128×64, 9 views) is all of its time. Here all slices of a block go at once:

* the volume is held in the plan's layout (``BatchPlan.layout``, ``to_layout``: per axis
  reversed, padded and de-interleaved into planes, ``(Px, Py, nz, Ry, Rx)``); MART converts once
  per call, not per block;
* splat and gather of every slice are static-window resamplings of all slices at once
  (``_resample.py``; ``BatchPlan.splat`` / ``gather``: per axis the windows of inputs every
  output can read at the fitted ``linear`` and ``q_offset``), a weighted sum of static slices
  per axis: contiguous slices of one plane, and the gather's phases are the planes;
* a view's window start ``st_{k,z}`` (``_project._starts``) varies over its slices by at most
  ``R − 2`` px per axis (``BatchPlan.shift``): with a per-view base ``b_k``, its bilinear shift
  of slice ``z`` is ``R_t × R_s`` taps ``V_t[k,z,r] · V_s[k,z,c]`` at offsets ``(r, c)`` from
  ``b_k``, so the forward is one product ``Y[k,r,c] = Σ_z V_t V_s Q_z`` and a static shift-and-add
  of ``Y`` over ``(r, c)``; the back projection is its adjoint (static windows of each canvas,
  one product with the same weights, summed over the block's views in the product).

The weights, clips and window starts are those of the slice loop, so both paths agree to float32
rounding (the sums run in another order). ``fit_geometry`` sets the plan when it pays (a small
footprint, few shift and resampling taps); otherwise ``ViewGeometry.plan`` is None and the slice
loop runs (the paper's size: its memory-bound path). The resampling weights are computed once
per jitted call (``prepare``) and held as inputs of the loops: computed inside a consumer,
XLA:CPU fuses them into every element's taps (5× slower, measured).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from lffsi_jax.flow import _resample as resample

MAX_FOOTPRINT = 1 << 14  # footprint cells (Hq·Wq) at most for the batched path
MAX_SHIFT_TAPS = 16  # R_t·R_s at most for the batched path
MAX_TAPS = 24  # input taps per output of a batched splat / gather at most


@dataclasses.dataclass(frozen=True)
class BatchPlan:
    """Static layout of the batched projection (set by ``fit_geometry``).

    layout: per axis ``(x, y)``, the voxels' ``_resample.Layout`` (None: none fits).
    splat: per axis ``(x, y)``, the layout → cells ``_resample.Resample``.
    gather: per axis ``(x, y)``, the cells → layout ``_resample.Resample``.
    shift: ``(R_t, R_s)`` shift taps of one view over all its slices.
    """

    layout: tuple[resample.Layout | None, resample.Layout | None]
    splat: tuple[resample.Resample | None, resample.Resample | None]
    gather: tuple[resample.Resample | None, resample.Resample | None]
    shift: tuple[int, int]


def window_starts(disparity, q_shape, view_shape, box) -> np.ndarray:
    """``(K, nz, 2)`` box window starts ``(t, s)`` of ``disparity (K, nz, 2)``, as
    ``_project._starts``."""
    n = np.floor(np.asarray(disparity, np.float32)).astype(np.int64)
    (qh, qw), (n_t, n_s) = q_shape, view_shape
    t = np.clip(n[..., 1] + qh + 1, 0, n_t + qh + 1)
    s = np.clip(n[..., 0] + qw + 1, 0, n_s + qw + 1)
    t0, t1, s0, s1 = box
    return np.stack(
        [np.clip(t - t0, 0, t1 - t0 - qh - 1), np.clip(s - s0, 0, s1 - s0 - qw - 1)], -1
    )


def shift_taps(starts: np.ndarray) -> tuple[int, int]:
    """``(R_t, R_s)``: the largest range over the slices of one view's window starts ``starts
    (K, nz, 2)``, plus the two bilinear taps."""
    span = starts.max(axis=1) - starts.min(axis=1)  # (K, 2)
    return int(span[:, 0].max()) + 2, int(span[:, 1].max()) + 2


def batch_plan(lin, q_offset, disparity, q_shape, vol_shape, view_shape, box) -> BatchPlan:
    """The plan of a separable geometry from its (concrete) ``lin (nz, 2, 2)``, ``q_offset
    (nz, 2)``, ``disparity (K, nz, 2)`` and canvas box."""
    _, ny, nx = vol_shape
    lin, q_offset = np.asarray(lin), np.asarray(q_offset)
    starts = window_starts(disparity, q_shape, view_shape, box)
    x, y = (
        resample.axis_plans(resample.cells(lin[:, a, a], q_offset[:, a], n, w), n, w)
        or (None, None, None)
        for a, n, w in ((0, nx, q_shape[1]), (1, ny, q_shape[0]))
    )
    return BatchPlan(*zip(x, y, strict=True), shift_taps(starts))


def pays(plan: BatchPlan, q_shape) -> bool:
    """The batched path is taken: a small footprint, few shift taps, few resampling taps."""
    rs = plan.splat + plan.gather
    return (
        None not in plan.layout
        and q_shape[0] * q_shape[1] <= MAX_FOOTPRINT
        and plan.shift[0] * plan.shift[1] <= MAX_SHIFT_TAPS
        and all(r is not None and r.taps * r.phases <= MAX_TAPS for r in rs)
    )


def check_plan(geom, box) -> None:
    """ValueError when the (concrete) geometry needs another plan than the one it carries."""
    if geom.plan is None or any(
        isinstance(a, jax.core.Tracer) for a in (geom.linear, geom.q_offset, geom.disparity)
    ):
        return
    need = batch_plan(
        geom.linear,
        geom.q_offset,
        geom.disparity,
        geom.q_shape,
        geom.vol_shape,
        geom.view_shape,
        box,
    )
    if not covers(geom.plan, need):
        raise ValueError(
            "the geometry's linear map, offsets or disparities moved beyond the batched "
            "projection's plan fit_geometry computed; rebuild the geometry with fit_geometry "
            "(or dataclasses.replace(plan=None))"
        )


def covers(plan: BatchPlan, need: BatchPlan) -> bool:
    """``plan`` serves a geometry that needs ``need``: the same resamplings, enough taps."""
    taps = all(a >= b for a, b in zip(plan.shift, need.shift, strict=True))
    same = (plan.layout, plan.splat, plan.gather) == (need.layout, need.splat, need.gather)
    return taps and same


class BatchWeights(eqx.Module):
    """The resampling weights of a geometry's plan (``prepare``): splat ``(x, y)`` and gather
    ``(x, y)``, each ``(phases, taps, nz, rows)``."""

    splat: tuple
    gather: tuple


def weights(geom) -> BatchWeights:
    """The weights of ``geom.plan`` for its ``linear`` and ``q_offset``."""
    (hq, wq), plan = geom.q_shape, geom.plan
    lin, off = geom.linear, geom.q_offset
    axes = ((lin[:, 0, 0], off[:, 0], wq), (lin[:, 1, 1], off[:, 1], hq))

    def of(rs, splat):
        return tuple(
            resample.weights(lay, r, *ax, splat)
            for lay, r, ax in zip(plan.layout, rs, axes, strict=True)
        )

    return BatchWeights(of(plan.splat, True), of(plan.gather, False))


def prepare(geom):
    """``geom`` carrying its batched weights: call once outside the loops of a jitted function,
    so XLA holds them in memory instead of recomputing them inside every consumer's fusion."""
    if geom.plan is None or geom.weights is not None:
        return geom
    return dataclasses.replace(geom, weights=weights(geom))


_prepare = eqx.filter_jit(prepare)


def prepared(geom):
    """``prepare`` for the un-jitted entry points (its own jitted call: the weights reach the
    driver as inputs); no call without a plan."""
    return geom if geom.plan is None or geom.weights is not None else _prepare(geom)


def _held(geom) -> BatchWeights:
    return weights(geom) if geom.weights is None else geom.weights


def layout_shape(geom) -> tuple[int, int, int, int, int]:
    """``(Px, Py, nz, Ry, Rx)``: the shape of a volume in the plan's layout."""
    lx, ly = geom.plan.layout
    return lx.planes, ly.planes, geom.vol_shape[0], ly.rows, lx.rows


def to_layout(geom, volume):
    """``volume (nz, ny, nx)`` → the plan's layout ``(Px, Py, nz, Ry, Rx)`` (zero padding)."""
    lx, ly = geom.plan.layout
    return resample.to_planes(resample.to_planes(volume, ly, 1), lx, 3)


def from_layout(geom, v):
    """Inverse of ``to_layout``: ``(Px, Py, nz, Ry, Rx)`` → ``(nz, ny, nx)``."""
    lx, ly = geom.plan.layout
    return resample.from_planes(resample.from_planes(v, lx, 3), ly, 1)


def splat_all(geom, volume):
    """Footprints ``(nz, Hq, Wq)`` of all slices of the layout ``volume (Px, Py, nz, Ry, Rx)``."""
    (lx, ly), (rx, ry), (wx, wy) = geom.plan.layout, geom.plan.splat, _held(geom).splat
    x = resample.splat(volume, lx, rx, wx, 1, 3)  # (Py, nz, Ry, Wq)
    # one row of padding: XLA:CPU then materialises the x stage instead of fusing it into every
    # tap of the y stage (10× its work, measured)
    x = jnp.pad(x, ((0, 0), (0, 0), (0, 1), (0, 0)))
    return resample.splat(x, ly, ry, wy, 0, 1)


def gather_all(geom, q):
    """Adjoint of ``splat_all``: footprints ``(nz, Hq, Wq)`` → layout ``(Px, Py, nz, Ry, Rx)``."""
    (lx, ly), (rx, ry), (wx, wy) = geom.plan.layout, geom.plan.gather, _held(geom).gather
    y = resample.gather(q, ly, ry, wy, 0, 1)  # (Py, nz, Ry, Wq)
    return resample.gather(y, lx, rx, wx, 1, 3)


def _shift_weights(geom, f, st, box):
    """Per view, the base window start ``(B, 2)`` and the taps ``(B·R_t·R_s, nz)`` of the shifts
    ``f, st (nz, B, 2)`` (fractions, window starts; ``_project._starts``) relative to it."""
    rt, rs = geom.plan.shift
    top = jnp.array([box[0] - geom.q_shape[0] - rt + 1, box[1] - geom.q_shape[1] - rs + 1])
    base = jnp.minimum(jnp.min(st, axis=0), top[None])  # (B, 2): the window stays in the box
    rho = st - base[None]  # (nz, B, 2), within [0, R − 2]

    def taps(rho, f, n):
        r = jnp.arange(n)[None, None, :]
        return jnp.where(r == rho[..., None], 1 - f[..., None], 0.0) + jnp.where(
            r == rho[..., None] + 1, f[..., None], 0.0
        )  # (nz, B, n)

    vt, vs = taps(rho[..., 0], f[..., 1], rt), taps(rho[..., 1], f[..., 0], rs)
    m = vt[:, :, :, None] * vs[:, :, None, :]  # (nz, B, R_t, R_s)
    return base, m.reshape(m.shape[0], -1).T


def forward_block(geom, volume, f, st, box):
    """Canvases ``(B, box_t, box_s)`` of the layout ``volume``; ``f, st (nz, B, 2)`` as
    ``_shift_weights``."""
    rt, rs = geom.plan.shift
    hq, wq = geom.q_shape
    base, m = _shift_weights(geom, f, st, box)
    n_b = base.shape[0]
    q = splat_all(geom, volume)
    y = (m @ q.reshape(q.shape[0], -1)).reshape(n_b, rt, rs, hq, wq)
    y = jnp.pad(y, ((0, 0), (0, 0), (0, 0), (rt - 1, rt - 1), (rs - 1, rs - 1)))
    size = (hq + rt - 1, wq + rs - 1)  # the window: tap (r, c) of Y sits at offset (r, c)
    win = sum(
        y[:, r, c, rt - 1 - r : rt - 1 - r + size[0], rs - 1 - c : rs - 1 - c + size[1]]
        for r in range(rt)
        for c in range(rs)
    )
    canvases = jnp.zeros((n_b, *box), volume.dtype)
    for k in range(n_b):  # one window per view, in place
        canvases = lax.dynamic_update_slice(canvases, win[k][None], (k, base[k, 0], base[k, 1]))
    return canvases


def back_block(geom, canvases, f, st):
    """Adjoint of ``forward_block`` summed over the views: canvases → the layout
    ``(Px, Py, nz, Ry, Rx)``."""
    rt, rs = geom.plan.shift
    hq, wq = geom.q_shape
    base, m = _shift_weights(geom, f, st, canvases.shape[1:])
    size = (hq + rt - 1, wq + rs - 1)
    win = jnp.stack(
        [
            lax.dynamic_slice(canvases[k], (base[k, 0], base[k, 1]), size)
            for k in range(canvases.shape[0])
        ]
    )
    taps = jnp.stack(
        [win[:, r : r + hq, c : c + wq] for r in range(rt) for c in range(rs)], axis=1
    )  # (B, R_t·R_s, Hq, Wq): the order of m's rows
    g = m.T @ taps.reshape(m.shape[0], -1)
    return gather_all(geom, g.reshape(-1, hq, wq))
