"""Static-window 1-D resampling of all depth slices at once: the splat (voxels → footprint cells)
and its adjoint the gather (cells → voxels) of ``_batched.py`` (issue 15.1, sixth and seventh
passes).

The voxels of an axis are held in a :class:`Layout`: reversed when the axis is flipped (so
cells grow with the layout index), padded, and de-interleaved into ``planes`` planes of ``rows``
(layout index ``planes·m + p`` is row ``m`` of plane ``p``). Output ``o`` of a resampling reads
``taps`` inputs from a window that moves by a static ``step`` per output (in ``phases``
interleaved sets), the same for every slice, so every tap is one static slice of the input and
one axis' resampling of all slices is a single weighted sum (a loop fusion, no gather). When the
splat's step equals the planes (``planes > 1``), its taps are contiguous slices of one plane and
the gather's phases are the planes themselves (no strided reads, no interleave). The windows
come from the fitted ``linear`` and ``q_offset`` (``axis_plans``); the weights are those of
``_footprint._deposit``, so the result equals the dense interpolation matrices' product.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from jax import lax

from lffsi_jax.flow._footprint import _deposit

MAX_PHASES = 6  # interleaved window sets tried per axis


@dataclasses.dataclass(frozen=True)
class Layout:
    """Voxels ``i < n`` of an axis at layout index ``(n − 1 − i if flip else i) + lo``, held as
    ``planes`` planes of ``rows`` (index ``planes·m + p``: row ``m`` of plane ``p``)."""

    flip: bool
    lo: int
    planes: int
    rows: int
    n: int

    def voxel(self, k: np.ndarray) -> np.ndarray:
        """Voxel index of layout indices ``k`` (−1: padding)."""
        i = np.asarray(k) - self.lo
        i = np.where((i >= 0) & (i < self.n), i, -1)
        return np.where(i >= 0, self.n - 1 - i, -1) if self.flip else i


def to_planes(u, lay: Layout, axis: int):
    """``u`` with ``lay.n`` voxels on ``axis`` → the layout: ``(planes, …)`` with its rows on
    ``axis + 1`` (reversed, zero-padded, de-interleaved)."""
    u = jnp.flip(u, axis) if lay.flip else u
    pad = [(0, 0)] * u.ndim
    pad[axis] = (lay.lo, lay.planes * lay.rows - lay.n - lay.lo)
    u = jnp.pad(u, pad)
    u = u.reshape(*u.shape[:axis], lay.rows, lay.planes, *u.shape[axis + 1 :])
    return jnp.moveaxis(u, axis + 1, 0)


def from_planes(v, lay: Layout, axis: int):
    """Inverse of ``to_planes``: ``(planes, …)`` with rows on ``axis + 1`` → ``lay.n`` voxels on
    ``axis``."""
    v = jnp.moveaxis(v, 0, axis + 1)
    v = v.reshape(*v.shape[:axis], lay.rows * lay.planes, *v.shape[axis + 2 :])
    v = lax.slice_in_dim(v, lay.lo, lay.lo + lay.n, axis=axis)
    return jnp.flip(v, axis) if lay.flip else v


@dataclasses.dataclass(frozen=True)
class Resample:
    """Static windows of a 1-D resampling ``out[o] = Σ_j W[z, o, j] · in[idx(o, j)]``: output
    ``o = phases·m + p`` reads ``taps`` inputs from ``step·m + starts[p]`` of the input padded by
    ``pad``; ``n_out`` outputs of ``n_in`` inputs (a splat's inputs and a gather's outputs are
    layout indices)."""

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
        return self.step * m + np.asarray(self.starts)[None, :, None] - self.pad[0] + j

    def out(self) -> np.ndarray:
        """``(rows, phases, 1)`` output index of every tap."""
        return (np.arange(self.rows)[:, None] * self.phases + np.arange(self.phases))[..., None]


def _fit(lo, hi, n_in: int, phases=None) -> Resample | None:
    """The fewest taps covering the (increasing) inputs ``[lo[o], hi[o]]`` each output needs
    (``lo > hi``: none), over 1 … MAX_PHASES phases (or exactly ``phases``)."""
    o = np.nonzero(lo <= hi)[0]
    if o.size < 2:
        return None
    slope = (lo[o[-1]] - lo[o[0]]) / max(o[-1] - o[0], 1)
    best = None
    for ph in range(1, MAX_PHASES + 1) if phases is None else [phases]:
        step = int(round(slope * ph))
        if step < 1:
            continue
        m, p = o // ph, o % ph
        starts, taps = np.zeros(ph, np.int64), 1
        for q in range(ph):
            sel = p == q
            if sel.any():
                starts[q] = np.min(lo[o][sel] - step * m[sel]) - 1  # ±1 for float32 rounding
                taps = max(taps, int(np.max(hi[o][sel] - step * m[sel] - starts[q])) + 2)
        if best is None or taps * ph < best[0]:
            best = (taps * ph, ph, step, starts, taps)
    if best is None:
        return None
    _, ph, step, starts, taps = best
    rows = -(-lo.size // ph)
    pad_lo = max(0, -int(starts.min()))
    pad_hi = max(0, step * (rows - 1) + int(starts.max()) + taps - n_in)
    starts = tuple(int(v) + pad_lo for v in starts)
    return Resample(ph, step, starts, taps, (pad_lo, pad_hi), n_in, lo.size)


def cells(a, b, n: int, w: int) -> np.ndarray:
    """``(nz, n)`` deposit cells ``c0`` of every slice's voxels (``_deposit`` in float32)."""
    i = np.arange(n, dtype=np.float32)
    c = np.clip(a.astype(np.float32)[:, None] * i + b.astype(np.float32)[:, None], 0.0, w - 1.0)
    return np.clip(np.floor(c), 0, w - 2).astype(np.int64)


def _splat_windows(c0: np.ndarray, w: int):
    """``(lo, hi)`` per cell: the first and last (layout-ordered) voxel depositing on it."""
    big = np.iinfo(np.int64).max
    lo, hi = np.full(w, big), np.full(w, -1)
    i = np.broadcast_to(np.arange(c0.shape[1]), c0.shape)
    for c in (c0, c0 + 1):  # the voxels depositing on each cell, over all slices
        np.minimum.at(lo, c.ravel(), i.ravel())
        np.maximum.at(hi, c.ravel(), i.ravel())
    return np.where(hi >= 0, lo, 1), np.where(hi >= 0, hi, 0)


def _plans(c0: np.ndarray, n: int, w: int, flip: bool, planes: int):
    """(layout, splat, gather) of one axis with ``planes`` planes, or None when none fits."""
    lo, hi = _splat_windows(c0, w)
    splat = _fit(lo, hi, n, phases=1 if planes > 1 else None)
    if splat is None or (planes > 1 and splat.step != planes):
        return None
    front = splat.pad[0]
    reach = splat.step * (splat.rows - 1) + max(splat.starts) + splat.taps  # layout inputs read
    rows = -(-max(reach, front + n) // planes)
    layout = Layout(flip, front, planes, rows, n)
    splat = dataclasses.replace(splat, pad=(0, 0), n_in=planes * rows)
    # the cells each layout position reads (none at the padding)
    need_lo = np.full(planes * rows, 1)
    need_hi = np.zeros(planes * rows, np.int64)
    need_lo[front : front + n], need_hi[front : front + n] = c0.min(0), c0.max(0) + 1
    gather = _fit(need_lo, need_hi, w, phases=planes if planes > 1 else None)
    if gather is None or (planes > 1 and gather.phases != planes):
        return None
    return layout, splat, gather


def axis_plans(c0: np.ndarray, n: int, w: int):
    """(layout, splat, gather) of one axis from its deposit cells ``c0 (nz, n)``: de-interleaved
    planes when the splat's step allows it, else one plane (strided taps); None: none fits."""
    flip = bool(np.sum(c0[:, -1] - c0[:, 0]) < 0)  # cells fall as the voxel index grows
    c0 = c0[:, ::-1] if flip else c0
    lo, hi = _splat_windows(c0, w)
    free = _fit(lo, hi, n)
    if free is not None and free.phases == 1 and 1 < free.step <= MAX_PHASES:
        fitted = _plans(c0, n, w, flip, free.step)
        if fitted is not None:
            return fitted
    return _plans(c0, n, w, flip, 1)


def weights(lay: Layout, r: Resample, a, b, w: int, splat: bool):
    """``(phases, taps, nz, rows)`` weights of ``r`` for every slice of an axis whose voxel
    ``i`` lies at ``a·i + b`` on ``w`` cells (``a, b (nz,)``): splat (``splat``, layout → cells)
    or gather (cells → layout), the weights of ``_footprint._deposit``; zero at the padding."""
    k, o = r.index(), np.broadcast_to(r.out(), (r.rows, r.phases, r.taps))
    vox, cell = (lay.voxel(k), o) if splat else (lay.voxel(o), k)
    a, b = a[:, None, None, None], b[:, None, None, None]
    c0, f = _deposit(a, b, lay.n, w, jnp.asarray(vox, jnp.float32)[None])
    cell = jnp.asarray(cell, jnp.float32)[None]
    wts = jnp.where(c0 == cell, 1 - f, 0.0) + jnp.where(c0 + 1 == cell, f, 0.0)
    wts = jnp.where(jnp.asarray(vox >= 0)[None], wts, 0.0)
    return jnp.transpose(wts, (2, 3, 0, 1))  # each tap's (nz, rows) contiguous: vector loads


def _weight(wts, p: int, j: int, ndim: int, z_axis: int, axis: int):
    """Tap ``(p, j)`` of ``wts (phases, taps, nz, rows)`` broadcast to an ``ndim`` array whose
    slices lie on ``z_axis`` and rows on ``axis``."""
    shape = [1] * ndim
    shape[z_axis], shape[axis] = wts.shape[2:]
    return wts[p, j].reshape(shape)


def _interleave(phases, axis: int, n_out: int):
    """Phase results stacked on a new leading axis, then interleaved along ``axis`` (stacked
    next to ``axis``, XLA:CPU fuses the interleave into a consumer's loop, 3× slower)."""
    if len(phases) == 1:
        out = phases[0]
    else:
        out = jnp.moveaxis(jnp.stack(phases), 0, axis + 1)
        shape = list(phases[0].shape)
        shape[axis] *= len(phases)
        out = out.reshape(shape)
    return lax.slice_in_dim(out, 0, n_out, axis=axis)


def splat(u, lay: Layout, r: Resample, wts, z_axis: int, axis: int):
    """Resample ``u (planes, …)`` (the layout's planes leading, their rows on ``axis + 1``) to
    ``n_out`` cells on ``axis`` of the result (``u`` without its planes axis)."""
    nd = u.ndim - 1
    phases = []
    for p in range(r.phases):
        acc = 0.0
        for j in range(r.taps):
            s = r.starts[p] + j
            if lay.planes > 1:  # step == planes: a contiguous slice of plane s mod planes
                x = lax.slice_in_dim(
                    u[s % lay.planes], s // lay.planes, s // lay.planes + r.rows, 1, axis
                )
            else:
                x = lax.slice_in_dim(u[0], s, s + r.step * (r.rows - 1) + 1, r.step, axis)
            acc = acc + _weight(wts, p, j, nd, z_axis, axis) * x
        phases.append(acc)
    return _interleave(phases, axis, r.n_out)


def gather(q, lay: Layout, r: Resample, wts, z_axis: int, axis: int):
    """Adjoint of ``splat``: cells on ``axis`` of ``q`` → the layout's planes (leading) of
    ``rows`` on ``axis + 1``."""
    pad = [(0, 0)] * q.ndim
    pad[axis] = r.pad
    q = jnp.pad(q, pad)
    end = r.step * (r.rows - 1) + 1
    phases = []
    for p in range(r.phases):
        acc = 0.0
        for j in range(r.taps):
            s = r.starts[p] + j
            x = lax.slice_in_dim(q, s, s + end, r.step, axis)
            acc = acc + _weight(wts, p, j, q.ndim, z_axis, axis) * x
        phases.append(acc)
    if lay.planes > 1:  # the phases are the planes
        return jnp.stack(phases)
    return _interleave(phases, axis, lay.rows)[None]
