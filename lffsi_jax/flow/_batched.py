"""Projection of a small separable geometry as a few large fusions (issue 15.1, sixth pass).

The slice loop of ``_project.py`` costs ≈ 25 XLA thunks per (slice, block) step, which at a
small volume (128×128×64, 9 views) is all of its time. Here all slices of a block go at once:

* splat and gather of every slice are block-banded batched products over the depth axis, with
  static windows (``BatchPlan.splat`` / ``gather``: the voxels, resp. footprint cells, each block
  of cells, resp. voxels, can reach at the fitted ``linear`` and ``q_offset``);
* a view's window start ``st_{k,z}`` (``_project._starts``) varies over its slices by at most
  ``R − 2`` px per axis (``BatchPlan.shift``): with a per-view base ``b_k``, its bilinear shift
  of slice ``z`` is ``R_t × R_s`` taps ``V_t[k,z,r] · V_s[k,z,c]`` at offsets ``(r, c)`` from
  ``b_k``, so the forward is one product ``Y[k,r,c] = Σ_z V_t V_s Q_z`` and a static shift-and-add
  of ``Y`` over ``(r, c)``; the back projection is its adjoint (static windows of each canvas,
  one product with the same weights, summed over the block's views in the product).

The weights, clips and window starts are those of the slice loop, so both paths agree to float32
rounding (the sums run in another order). ``fit_geometry`` sets the plan when it pays (a small
footprint and few shift taps); otherwise ``ViewGeometry.plan`` is None and the slice loop runs.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax

from lffsi_jax.flow._footprint import _deposit

MAX_FOOTPRINT = 1 << 14  # footprint cells (Hq·Wq) at most for the batched path
MAX_SHIFT_TAPS = 16  # R_t·R_s at most for the batched path
MAX_TAPS = 24  # input taps per output of a batched splat / gather at most
MAX_PHASES = 6


@dataclasses.dataclass(frozen=True)
class Resample:
    """Static windows of a 1-D resampling ``out[o] = Σ_j W[z, o, j] · in[idx(o, j)]``: output
    ``o = phases·m + p`` reads ``K`` inputs from ``step·m + starts[p]`` of the input, reversed
    first when ``flip``, padded by ``pad``; ``n_out`` outputs of ``n_in`` inputs."""

    flip: bool
    phases: int
    step: int
    starts: tuple[int, ...]
    taps: int
    pad: tuple[int, int]
    n_in: int
    n_out: int

    @property
    def rows(self) -> int:
        return -(-self.n_out // self.phases)

    def index(self) -> np.ndarray:
        """``(rows, phases, taps)`` unpadded input index of every tap (may lie outside)."""
        m = np.arange(self.rows)[:, None, None]
        j = np.arange(self.taps)[None, None, :]
        i = self.step * m + np.asarray(self.starts)[None, :, None] - self.pad[0] + j
        return self.n_in - 1 - i if self.flip else i


@dataclasses.dataclass(frozen=True)
class BatchPlan:
    """Static layout of the batched projection (set by ``fit_geometry``).

    splat: per axis ``(x, y)``, the voxels → footprint cells :class:`Resample` (None: no fit).
    gather: per axis ``(x, y)``, the footprint cells → voxels :class:`Resample`.
    shift: ``(R_t, R_s)`` shift taps of one view over all its slices.
    """

    splat: tuple[Resample | None, Resample | None]
    gather: tuple[Resample | None, Resample | None]
    shift: tuple[int, int]


def _fit(lo: np.ndarray, hi: np.ndarray, n_in: int) -> Resample | None:
    """The fewest taps covering the inputs ``[lo[o], hi[o]]`` each output needs (``lo > hi``:
    none), over 1 … MAX_PHASES phases."""
    n_out = lo.size
    ok = lo <= hi
    o = np.nonzero(ok)[0]
    if o.size < 2:
        return None
    flip = bool(lo[o[-1]] < lo[o[0]])
    if flip:
        lo, hi = n_in - 1 - hi, n_in - 1 - lo
    slope = (lo[o[-1]] - lo[o[0]]) / max(o[-1] - o[0], 1)
    best = None
    for phases in range(1, MAX_PHASES + 1):
        step = int(round(slope * phases))
        if step < 1:
            continue
        m, p = o // phases, o % phases
        starts = np.zeros(phases, np.int64)
        taps = 1
        for q in range(phases):
            sel = p == q
            if not sel.any():
                continue
            starts[q] = np.min(lo[o][sel] - step * m[sel]) - 1  # ±1 for float32 rounding
            taps = max(taps, int(np.max(hi[o][sel] - step * m[sel] - starts[q])) + 2)
        if best is None or taps * phases < best[0]:
            best = (taps * phases, phases, step, starts, taps)
    if best is None:
        return None
    _, phases, step, starts, taps = best
    rows = -(-n_out // phases)
    lo_pad = max(0, -int(starts.min()))
    hi_pad = max(0, step * (rows - 1) + int(starts.max()) + taps - n_in)
    starts = tuple(int(v) + lo_pad for v in starts)
    return Resample(flip, phases, step, starts, taps, (lo_pad, hi_pad), n_in, n_out)


def _cells(a, b, n: int, w: int) -> np.ndarray:
    """``(nz, n)`` deposit cells ``c0`` of every slice's voxels (``_deposit`` in float32)."""
    i = np.arange(n, dtype=np.float32)
    c = np.clip(a.astype(np.float32)[:, None] * i + b.astype(np.float32)[:, None], 0.0, w - 1.0)
    return np.clip(np.floor(c), 0, w - 2).astype(np.int64)


def _axis_plans(c0: np.ndarray, n: int, w: int):
    """(splat, gather) resamplings of one axis from its deposit cells ``c0 (nz, n)``."""
    big = np.iinfo(np.int64).max
    lo, hi = np.full(w, big), np.full(w, -1)
    i = np.broadcast_to(np.arange(n), c0.shape)
    for c in (c0, c0 + 1):  # the voxels depositing on each cell, over all slices
        np.minimum.at(lo, c.ravel(), i.ravel())
        np.maximum.at(hi, c.ravel(), i.ravel())
    splat = _fit(np.where(hi >= 0, lo, 1), np.where(hi >= 0, hi, 0), n)
    gather = _fit(c0.min(axis=0), c0.max(axis=0) + 1, w)  # the cells each voxel reads
    return splat, gather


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
    x = _axis_plans(_cells(lin[:, 0, 0], q_offset[:, 0], nx, q_shape[1]), nx, q_shape[1])
    y = _axis_plans(_cells(lin[:, 1, 1], q_offset[:, 1], ny, q_shape[0]), ny, q_shape[0])
    return BatchPlan((x[0], y[0]), (x[1], y[1]), shift_taps(starts))


def pays(plan: BatchPlan, q_shape) -> bool:
    """The batched path is taken: a small footprint, few shift taps, few resampling taps."""
    rs = plan.splat + plan.gather
    return (
        q_shape[0] * q_shape[1] <= MAX_FOOTPRINT
        and plan.shift[0] * plan.shift[1] <= MAX_SHIFT_TAPS
        and all(r is not None and r.taps * r.phases <= MAX_TAPS for r in rs)
    )


def covers(plan: BatchPlan, need: BatchPlan) -> bool:
    """``plan`` serves a geometry that needs ``need``: the same resamplings, enough taps."""
    taps = all(a >= b for a, b in zip(plan.shift, need.shift, strict=True))
    return taps and plan.splat == need.splat and plan.gather == need.gather


def _weights(r: Resample, a, b, n: int, w: int, splat: bool):
    """``(nz, rows, phases, taps)`` weights of ``r`` for every slice of an axis whose voxel
    ``i`` lies at ``a·i + b`` on ``w`` cells (``a, b (nz,)``): splat (``splat``, voxels → cells)
    or gather (cells → voxels), the weights of ``_footprint._deposit``."""
    idx = jnp.asarray(r.index(), jnp.float32)[None]
    out = np.arange(r.rows)[:, None] * r.phases + np.arange(r.phases)[None, :]
    out = jnp.asarray(out, jnp.float32)[None, :, :, None]
    a, b = a[:, None, None, None], b[:, None, None, None]
    vox, cell = (idx, out) if splat else (out, idx)
    c0, f = _deposit(a, b, n, w, vox)
    wts = jnp.where(c0 == cell, 1 - f, 0.0) + jnp.where(c0 + 1 == cell, f, 0.0)
    return jnp.where((idx >= 0) & (idx < n), wts, 0.0) if splat else wts


def _apply(u, r: Resample, wts, axis: int):
    """Resample ``u (nz, ·, ·)`` along ``axis`` (1 or 2): ``taps`` strided static slices per
    phase, weighted and summed in one fusion, the phases interleaved."""
    u = jnp.flip(u, axis) if r.flip else u
    pad = [(0, 0)] * 3
    pad[axis] = r.pad
    u = jnp.pad(u, pad)
    end = r.step * (r.rows - 1) + 1
    phases = []
    for p in range(r.phases):
        acc = 0.0
        for j in range(r.taps):
            s = r.starts[p] + j
            w = wts[:, :, p, j]
            w = w[:, None, :] if axis == 2 else w[:, :, None]
            acc = acc + w * lax.slice_in_dim(u, s, s + end, stride=r.step, axis=axis)
        phases.append(acc)
    # phases stacked on a new leading axis, then interleaved: stacked next to ``axis``, XLA:CPU
    # fuses the interleave into a consumer's loop and that loop runs 3× slower (measured)
    out = phases[0] if r.phases == 1 else jnp.moveaxis(jnp.stack(phases), 0, axis + 1)
    shape = list(u.shape)
    shape[axis] = r.rows * r.phases
    return lax.slice_in_dim(out.reshape(shape), 0, r.n_out, axis=axis)


class BatchWeights(eqx.Module):
    """The resampling weights of a geometry's plan (``prepare``): splat ``(x, y)`` and gather
    ``(x, y)``, each ``(nz, rows, phases, taps)``."""

    splat: tuple
    gather: tuple


def weights(geom) -> BatchWeights:
    """The weights of ``geom.plan`` for its ``linear`` and ``q_offset``."""
    (hq, wq), (_, ny, nx) = geom.q_shape, geom.vol_shape
    lin, off = geom.linear, geom.q_offset
    axes = ((lin[:, 0, 0], off[:, 0], nx, wq), (lin[:, 1, 1], off[:, 1], ny, hq))
    return BatchWeights(
        tuple(_weights(r, *ax, True) for r, ax in zip(geom.plan.splat, axes, strict=True)),
        tuple(_weights(r, *ax, False) for r, ax in zip(geom.plan.gather, axes, strict=True)),
    )


def prepare(geom):
    """``geom`` carrying its batched weights: call once outside the loops of a jitted function,
    so XLA holds them in memory instead of recomputing them inside every consumer's fusion."""
    if geom.plan is None or geom.weights is not None:
        return geom
    return dataclasses.replace(geom, weights=weights(geom))


prepared = eqx.filter_jit(prepare)  # for the un-jitted entry points: weights as jit inputs


def _held(geom) -> BatchWeights:
    return weights(geom) if geom.weights is None else geom.weights


def splat_all(geom, volume):
    """Footprints ``(nz, Hq, Wq)`` of all slices of ``volume (nz, ny, nx)``."""
    (rx, ry), (wx, wy) = geom.plan.splat, _held(geom).splat
    return _apply(_apply(volume, rx, wx, 2), ry, wy, 1)


def gather_all(geom, q):
    """Adjoint of ``splat_all``: footprints ``(nz, Hq, Wq)`` → volume ``(nz, ny, nx)``."""
    (rx, ry), (wx, wy) = geom.plan.gather, _held(geom).gather
    return _apply(_apply(q, rx, wx, 2), ry, wy, 1)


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
    """Canvases ``(B, box_t, box_s)`` of ``volume``; ``f, st (nz, B, 2)`` as ``_shift_weights``."""
    rt, rs = geom.plan.shift
    hq, wq = geom.q_shape
    base, m = _shift_weights(geom, f, st, box)
    n_b = base.shape[0]
    y = (m @ splat_all(geom, volume).reshape(volume.shape[0], -1)).reshape(n_b, rt, rs, hq, wq)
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
    """Adjoint of ``forward_block`` summed over the views: canvases → ``(nz, ny, nx)``."""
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
