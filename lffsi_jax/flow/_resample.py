"""Static-window 1-D resampling of all depth slices at once: the splat (voxels → footprint cells)
and its adjoint the gather (cells → voxels) of ``_batched.py`` (issue 15.1, sixth pass).

Output ``o`` of an axis reads ``taps`` inputs from a window that moves by a static ``step`` per
output (in ``phases`` interleaved sets, the input reversed first on a flipped axis), the same for
every slice, so every tap is one strided static slice of the input and one axis' resampling of
all slices is a single weighted sum (a loop fusion, no gather). The windows come from the
fitted ``linear`` and ``q_offset`` (``axis_plans``); the weights are those of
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


def cells(a, b, n: int, w: int) -> np.ndarray:
    """``(nz, n)`` deposit cells ``c0`` of every slice's voxels (``_deposit`` in float32)."""
    i = np.arange(n, dtype=np.float32)
    c = np.clip(a.astype(np.float32)[:, None] * i + b.astype(np.float32)[:, None], 0.0, w - 1.0)
    return np.clip(np.floor(c), 0, w - 2).astype(np.int64)


def axis_plans(c0: np.ndarray, n: int, w: int):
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


def weights(r: Resample, a, b, n: int, w: int, splat: bool):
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


def apply(u, r: Resample, wts, axis: int):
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
