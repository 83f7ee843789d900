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

import jax.numpy as jnp
import numpy as np
from jax import lax

from lffsi_jax.flow._footprint import _deposit

CELLS = 22  # footprint cells per block of the batched splat's banded products
VOXELS = 32  # voxels per block of the batched gather's banded products
MAX_FOOTPRINT = 1 << 14  # footprint cells (Hq·Wq) at most for the batched path
MAX_SHIFT_TAPS = 16  # R_t·R_s at most for the batched path


@dataclasses.dataclass(frozen=True)
class BatchPlan:
    """Static layout of the batched projection (set by ``fit_geometry``).

    splat: per axis ``(x, y)``, ``(starts, span)``: block ``b`` of ``CELLS`` footprint cells reads
        the voxels ``[starts[b], starts[b] + span)``.
    gather: per axis ``(x, y)``, ``(starts, span)``: block ``b`` of ``VOXELS`` voxels reads the
        cells ``[starts[b], starts[b] + span)``.
    shift: ``(R_t, R_s)`` shift taps of one view over all its slices.
    """

    splat: tuple[tuple[tuple[int, ...], int], tuple[tuple[int, ...], int]]
    gather: tuple[tuple[tuple[int, ...], int], tuple[tuple[int, ...], int]]
    shift: tuple[int, int]


def _cells(a, b, n: int, w: int) -> np.ndarray:
    """``(nz, n)`` deposit cells ``c0`` of every slice's voxels (``_deposit`` in float32)."""
    i = np.arange(n, dtype=np.float32)
    c = np.clip(a.astype(np.float32)[:, None] * i + b.astype(np.float32)[:, None], 0.0, w - 1.0)
    return np.clip(np.floor(c), 0, w - 2).astype(np.int64)


def _windows(lo: list[int], hi: list[int], n: int) -> tuple[tuple[int, ...], int]:
    """Windows of one common span over ``[lo_b, hi_b]`` (±1 for rounding), inside ``[0, n)``."""
    span = min(n, max(h - lo_b for lo_b, h in zip(lo, hi, strict=True)) + 3)
    return tuple(int(np.clip(v - 1, 0, n - span)) for v in lo), int(span)


def _axis_windows(c0: np.ndarray, n: int, w: int):
    """(splat windows, gather windows) of one axis from its deposit cells ``c0 (nz, n)``."""
    lo, hi = [], []
    for b in range(-(-w // CELLS)):  # voxels whose two cells c0, c0 + 1 touch the block
        hit = np.nonzero(((c0 + 1 >= b * CELLS) & (c0 < (b + 1) * CELLS)).any(axis=0))[0]
        lo.append(int(hit.min()) if hit.size else 0)
        hi.append(int(hit.max()) if hit.size else 0)
    splat = _windows(lo, hi, n)
    blocks = [c0[:, b * VOXELS : (b + 1) * VOXELS] for b in range(-(-n // VOXELS))]
    gather = _windows([int(c.min()) for c in blocks], [int(c.max()) + 1 for c in blocks], w)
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
    x = _axis_windows(_cells(lin[:, 0, 0], q_offset[:, 0], nx, q_shape[1]), nx, q_shape[1])
    y = _axis_windows(_cells(lin[:, 1, 1], q_offset[:, 1], ny, q_shape[0]), ny, q_shape[0])
    return BatchPlan((x[0], y[0]), (x[1], y[1]), shift_taps(starts))


def pays(plan: BatchPlan, q_shape) -> bool:
    """The batched path is taken: a small footprint and few shift taps."""
    return q_shape[0] * q_shape[1] <= MAX_FOOTPRINT and plan.shift[0] * plan.shift[1] <= (
        MAX_SHIFT_TAPS
    )


def covers(plan: BatchPlan, need: BatchPlan) -> bool:
    """Every window of ``need`` lies inside the same window of ``plan``, and its taps fit."""

    def inside(have, want):
        (s0, n0), (s1, n1) = have, want
        return all(a <= b and b + n1 <= a + n0 for a, b in zip(s0, s1, strict=True))

    windows = zip(plan.splat + plan.gather, need.splat + need.gather, strict=True)
    taps = all(a >= b for a, b in zip(plan.shift, need.shift, strict=True))
    return taps and all(inside(h, w) for h, w in windows)


def _band(a, b, n: int, w: int, starts, span: int, splat: bool):
    """Weights of the banded products of one axis for all slices, ``(nz, nb, span, block)``:
    splat (``splat``): voxel ``starts[b] + l`` into cell ``b·CELLS + c``; gather: cell
    ``starts[b] + l`` into voxel ``b·VOXELS + v``. ``a, b (nz,)``: the axis' map per slice."""
    a, b = a[:, None, None, None], b[:, None, None, None]
    lo = jnp.asarray(starts, jnp.float32)[None, :, None, None]
    own = jnp.arange(CELLS if splat else VOXELS, dtype=jnp.float32)[None, None, None, :]
    first = jnp.arange(len(starts), dtype=jnp.float32)[None, :, None, None] * own.shape[-1]
    win = lo + jnp.arange(span, dtype=jnp.float32)[None, None, :, None]
    vox, cell = (win, first + own) if splat else (first + own, win)
    c0, f = _deposit(a, b, n, w, vox)
    return jnp.where(c0 == cell, 1 - f, 0.0) + jnp.where(c0 + 1 == cell, f, 0.0)


def _along_x(x, wts, starts, span, n_out):
    """``x (nz, m, n) → (nz, m, n_out)``: each block's static window times its weights."""
    slabs = jnp.stack([x[..., s : s + span] for s in starts], axis=2)  # (nz, m, nb, span)
    out = jnp.einsum("zmbl,zblc->zmbc", slabs, wts)
    return out.reshape(*out.shape[:2], -1)[..., :n_out]


def _along_y(x, wts, starts, span, n_out):
    """``x (nz, n, m) → (nz, n_out, m)``, as ``_along_x`` along the middle axis."""
    slabs = jnp.stack([x[:, s : s + span] for s in starts], axis=1)  # (nz, nb, span, m)
    out = jnp.einsum("zblm,zblc->zbcm", slabs, wts)
    return out.reshape(out.shape[0], -1, out.shape[-1])[:, :n_out]


def splat_all(geom, volume):
    """Footprints ``(nz, Hq, Wq)`` of all slices of ``volume (nz, ny, nx)``."""
    (sx, nsx), (sy, nsy) = geom.plan.splat
    (hq, wq), (_, ny, nx) = geom.q_shape, geom.vol_shape
    lin, off = geom.linear, geom.q_offset
    wx = _band(lin[:, 0, 0], off[:, 0], nx, wq, sx, nsx, True)
    wy = _band(lin[:, 1, 1], off[:, 1], ny, hq, sy, nsy, True)
    return _along_y(_along_x(volume, wx, sx, nsx, wq), wy, sy, nsy, hq)


def gather_all(geom, q):
    """Adjoint of ``splat_all``: footprints ``(nz, Hq, Wq)`` → volume ``(nz, ny, nx)``."""
    (sx, nsx), (sy, nsy) = geom.plan.gather
    (hq, wq), (_, ny, nx) = geom.q_shape, geom.vol_shape
    lin, off = geom.linear, geom.q_offset
    wy = _band(lin[:, 1, 1], off[:, 1], ny, hq, sy, nsy, False)
    wx = _band(lin[:, 0, 0], off[:, 0], nx, wq, sx, nsx, False)
    return _along_x(_along_y(q, wy, sy, nsy, ny), wx, sx, nsx, nx)


def _shift_weights(geom, f, st, box):
    """Per view, the base window start ``(B, 2)`` and the taps ``(B·R_t·R_s, nz)`` of the shifts
    ``f, st (nz, B, 2)`` (fractions, window starts; ``_project._starts``) relative to it."""
    rt, rs = geom.plan.shift
    top = jnp.array([box[0] - geom.q_shape[0] - rt + 1, box[1] - geom.q_shape[1] - rs + 1])
    base = jnp.minimum(jnp.min(st, axis=0), top)  # (B, 2), so the window stays in the box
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
    win = sum(
        jnp.pad(y[:, r, c], ((0, 0), (r, rt - 1 - r), (c, rs - 1 - c)))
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
