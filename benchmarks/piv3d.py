"""3D PIV correlation: batched window pairs per second vs batched SciPy FFT correlation, and
piv3d end to end.

Usage: python benchmarks/piv3d.py [--small] [--skip-pairs] [--multipass ZxYxX [--skip-peer]
[--repeat N]]

Window pairs of 32³ voxels: ours = one jitted call (batched rfftn/irfftn, normalisation,
integer peak + 3-point Gaussian per axis, peak ratio); peer = the same with ``scipy.fft`` on all
windows at once (one batched rfftn/irfftn over the stack, ``workers=-1``, vectorised argmax and
3-point Gaussian fit). Both are timed by ``_common.measure`` (one warm-up, median of 3). Then
piv3d on a particle volume pair (2 passes of 32³ windows, 50 % overlap) with its accuracy
against the imposed shift. Beside both, the FFT bound: the transforms the correlation needs
(two forward ``rfftn`` and one inverse per pair) at the transform rate measured alone in the
same run. ``--multipass``: the paper's Table 2 passes (64→48→32→32, 50 % overlap) on a volume
pair of that shape, ours (default chunks) against ours with whole-grid window stacks (the
previous default) and a SciPy multipass peer (``scipy_multipass``), interleaved.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.fft as sfft
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, measure, report

from lffsi_jax.correlate import correlate_windows, find_peaks, piv3d, window_grid
from lffsi_jax.correlate._multipass import auto_window_batch
from lffsi_jax.correlate._testing import particle_pair


def scipy_batch(a, b):
    """Peer: normalised FFT correlation of all window pairs ``(n, *w)`` at once and the 3-point
    Gaussian subpixel peak per axis, ``(n, 3)`` voxels."""
    axes = (1, 2, 3)
    a = a - a.mean(axis=axes, keepdims=True)
    b = b - b.mean(axis=axes, keepdims=True)
    spec = np.conj(sfft.rfftn(a, axes=axes, workers=-1)) * sfft.rfftn(b, axes=axes, workers=-1)
    c = sfft.fftshift(sfft.irfftn(spec, s=a.shape[1:], axes=axes, workers=-1), axes=axes)
    c /= np.sqrt((a * a).sum(axis=axes) * (b * b).sum(axis=axes))[:, None, None, None]
    n, w = c.shape[0], c.shape[1:]
    flat = c.reshape(n, -1)
    p = np.stack(np.unravel_index(np.argmax(flat, axis=1), w), 1)  # (n, 3)
    p = np.clip(p, 1, np.array(w) - 2)
    strides = np.array([w[1] * w[2], w[2], 1])
    centre = (p * strides).sum(1)
    out = np.empty((n, 3))
    for k in range(3):
        lm, l0, lp = (
            np.log(
                np.maximum(
                    np.take_along_axis(flat, (centre + o * strides[k])[:, None], 1)[:, 0], 1e-9
                )
            )
            for o in (-1, 0, 1)
        )
        out[:, k] = p[:, k] - w[k] // 2 + 0.5 * (lm - lp) / (lm - 2 * l0 + lp)
    return out


def _linear_matrix(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``(len(dst), len(src))`` linear interpolation weights (constant beyond the ends)."""
    m = np.zeros((dst.size, src.size))
    if src.size == 1:
        m[:, 0] = 1.0
        return m
    x = np.clip(np.interp(dst, src, np.arange(src.size)), 0, src.size - 1 - 1e-9)
    i = np.floor(x).astype(int)
    m[np.arange(dst.size), i] = 1 - (x - i)
    m[np.arange(dst.size), i + 1] = x - i
    return m


def _resample(field: np.ndarray, mats: list[np.ndarray]) -> np.ndarray:
    """Separable resampling of a ``(gz, gy, gx)`` array by per-axis matrices."""
    for k, m in enumerate(mats):
        field = np.moveaxis(np.tensordot(m, field, axes=(1, k)), 0, k)
    return field


def scipy_multipass(a: np.ndarray, b: np.ndarray, windows, overlaps, orders) -> np.ndarray:
    """Peer: multipass window-deformation PIV with SciPy. Per pass: the previous field
    linearly interpolated to the voxels and the new centres (separable), both volumes
    deformed by ±half of it (``ndimage.map_coordinates``, spline order per pass), all windows
    cut and correlated at once (``scipy_batch``); invalid vectors take the predictor.
    Returns the last pass's ``(*counts, 3)`` displacement, voxels."""
    prev = prev_grid = None
    base = np.indices(a.shape, dtype=np.float32)
    for w, o, order in zip(windows, overlaps, orders, strict=True):
        g = window_grid(a.shape, w, o)
        if prev is None:
            pred, da, db = np.zeros((*g.counts, 3)), a, b
        else:
            cen = [_linear_matrix(prev_grid.centres(k), g.centres(k)) for k in range(3)]
            vox = [_linear_matrix(prev_grid.centres(k), np.arange(a.shape[k])) for k in range(3)]
            pred = np.stack([_resample(prev[..., c], cen) for c in range(3)], -1)
            half = np.stack([_resample(prev[..., c], vox) for c in range(3)]).astype(np.float32)
            half *= 0.5
            kw = dict(order=order, mode="nearest", output=np.float32)
            da = ndimage.map_coordinates(a, base - half, **kw)
            db = ndimage.map_coordinates(b, base + half, **kw)
        view = [np.lib.stride_tricks.sliding_window_view(v, g.window) for v in (da, db)]
        sz, sy, sx = (g.starts(k) for k in range(3))
        wa, wb = (v[np.ix_(sz, sy, sx)].reshape(-1, *g.window) for v in view)
        shift = scipy_batch(wa, wb).reshape(*g.counts, 3)
        prev = np.where(np.isfinite(shift), pred + shift, pred)
        prev_grid = g
    return prev


def transform_rate(window: tuple[int, ...], n: int) -> tuple[float, float]:
    """Forward ``rfftn`` of ``window``-sized float32 arrays per second of wall and of CPU time
    (XLA, chunks as in ``piv3d``; the inverse costs about the same), median of 3 after a
    warm-up. On a shared machine the CPU rate is the one to compare CPU times with."""
    x = jnp.asarray(np.random.default_rng(1).random((n, *window), np.float32))
    batch = min(n, auto_window_batch(window))
    f = jax.jit(
        lambda v: jax.lax.map(
            lambda c: jnp.fft.rfftn(c, axes=(1, 2, 3)), v.reshape(-1, batch, *window)
        )
    )
    t, _ = measure(f, x[: n // batch * batch])
    return n // batch * batch / t.wall, n // batch * batch / t.cpu


def bench_pairs(n: int, rng) -> None:
    """Batched 32³ window pairs: ours whole-stack and in chunks, the SciPy peer, the FFT bound."""
    shift = np.array([1.3, -0.6, 2.2])
    a, b = particle_pair((32, 32, 8 * 32), shift, rng, diameter=2.5, density=0.02)
    wa = np.stack(np.split(a, 8, axis=2))  # 8 windows of 32³ with true shift
    wb = np.stack(np.split(b, 8, axis=2))
    wa, wb = np.tile(wa, (n // 8, 1, 1, 1)), np.tile(wb, (n // 8, 1, 1, 1))
    ja, jb = jnp.asarray(wa), jnp.asarray(wb)
    batch = auto_window_batch((32, 32, 32))
    f = jax.jit(lambda x, y: find_peaks(correlate_windows(x, y, ndim=3), ndim=3))
    chunked = jax.jit(
        lambda x, y: jax.lax.map(
            lambda p: find_peaks(correlate_windows(*p, ndim=3), ndim=3),
            (x, y),
            batch_size=batch,
        )
    )
    rate, cpu_rate = transform_rate((32, 32, 32), n)
    ours, res = measure(f, ja, jb)
    ours_c, res_c = measure(chunked, ja, jb)
    peer, ref = measure(scipy_batch, wa, wb)
    bound, cpu_bound = 3 * n / rate, 3 * n / cpu_rate
    for name, t in (("whole stack", ours), (f"chunks of {batch}", ours_c)):
        report(
            f"{n} window pairs of 32³ (correlate + subpixel peak), ours {name}",
            t,
            peer,
            peer_name="SciPy batched",
            bound_s=bound,
            unit_count=n,
            unit="pairs",
        )
    print(
        f"FFT bound: 3 transforms of 32³ per pair at {rate:.4g} rfftn/s (XLA, measured alone) = "
        f"{rate / 3:.4g} pairs/s; the peer runs at {peer.wall / bound:.2f}× the bound. CPU "
        f"time: bound {cpu_bound:.3g} s, ours {ours.cpu / cpu_bound:.2f}× (whole stack), "
        f"{ours_c.cpu / cpu_bound:.2f}× (chunks), the peer {peer.cpu / cpu_bound:.2f}×"
    )
    for r in (res, res_c):
        print(f"max |ours - scipy| shift {np.nanmax(np.abs(np.asarray(r.shift) - ref)):.2e} voxel")


def bench_multipass(shape: tuple[int, ...], rng, *, peer: bool = True, repeat: int = 3) -> None:
    """The paper's Table 2 passes on one volume pair: ours (chunks), ours whole-grid, SciPy."""
    windows, overlaps = (64, 48, 32, 32), (32, 24, 16, 16)
    orders = (1, 1, 1, 3)  # piv3d's default per pass (the first pass is not deformed)
    shift = np.array([0.5, -0.7, 1.3])
    a, b = particle_pair(shape, shift, rng, diameter=2.5, density=0.0025)
    ja, jb = jnp.asarray(a), jnp.asarray(b)
    grids = [window_grid(shape, w, o) for w, o in zip(windows, overlaps, strict=True)]
    whole = max(g.n_windows for g in grids)
    ours, res = measure(lambda: piv3d(ja, jb, windows, overlaps), repeat=repeat)
    old, res_old = measure(
        lambda: piv3d(ja, jb, windows, overlaps, window_batch=whole), repeat=repeat
    )
    peer, ref = (
        measure(scipy_multipass, a, b, windows, overlaps, orders, repeat=repeat)
        if peer
        else (None, None)
    )
    bound = cpu_bound = 0.0
    for g in grids:  # 3 transforms per window pair, at the rate measured for its size
        rate, cpu_rate = transform_rate(g.window, min(g.n_windows, 256))
        bound, cpu_bound = bound + 3 * g.n_windows / rate, cpu_bound + 3 * g.n_windows / cpu_rate
    label = f"piv3d {shape} voxels, windows {windows}, {np.prod(grids[-1].counts)} vectors"
    report(f"{label}: ours (chunks)", ours, peer, peer_name="SciPy multipass", bound_s=bound)
    report(f"{label}: ours whole-grid stacks", old, peer, peer_name="SciPy multipass")
    print(f"chunks vs whole-grid: {old.wall / ours.wall:.2f}× wall, {old.cpu / ours.cpu:.2f}× cpu")
    print(
        f"FFT bound in CPU time (3 transforms per window pair): {cpu_bound:.3g} s; ours "
        f"{ours.cpu / cpu_bound:.2f}×, whole-grid {old.cpu / cpu_bound:.2f}×"
        + ("" if peer is None else f", SciPy {peer.cpu / cpu_bound:.2f}×")
    )
    d = float(np.nanmax(np.abs(np.asarray(res.displacement) - np.asarray(res_old.displacement))))
    print(f"max |chunks - whole-grid| displacement {d:.2e} voxel")
    for name, disp in (("ours", res.displacement), ("SciPy", ref)):
        if disp is None:
            continue
        err = np.asarray(disp).reshape(-1, 3) - shift
        print(f"RMS error {name} {np.sqrt(np.mean(err**2)):.4f} voxel")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="fewer pairs, smaller volume")
    ap.add_argument("--skip-pairs", action="store_true", help="only the volume benchmarks")
    ap.add_argument(
        "--multipass", default=None, help="ZxYxX: Table 2 passes on a volume pair of this shape"
    )
    ap.add_argument("--skip-peer", action="store_true", help="--multipass without SciPy")
    ap.add_argument("--repeat", type=int, default=3, help="--multipass: timed calls (median)")
    args = ap.parse_args()
    print(machine())
    rng = np.random.default_rng(0)
    if not args.skip_pairs:
        bench_pairs(256 if args.small else 1024, rng)
        size = (64, 64, 64) if args.small else (96, 96, 96)
        shift = np.array([1.3, -0.6, 2.2])
        va, vb = particle_pair(size, shift, rng, diameter=2.5, density=0.02)
        jva, jvb = jnp.asarray(va), jnp.asarray(vb)
        t, res = measure(lambda: piv3d(jva, jvb, (32, 32), (16, 16)))
        err = np.asarray(res.displacement).reshape(-1, 3) - shift
        nvec = err.shape[0]
        report(
            f"piv3d {size} voxels, windows (32, 32) overlap 16, {nvec} vectors",
            t,
            unit_count=2 * nvec,
            unit="window pairs (both passes)",
        )
        print(f"RMS error {np.sqrt(np.mean(err**2)):.4f} voxel, bias {np.round(err.mean(0), 4)}")
    if args.multipass:
        shape = tuple(int(v) for v in args.multipass.split("x"))
        bench_multipass(shape, rng, peer=not args.skip_peer, repeat=args.repeat)


if __name__ == "__main__":
    main()
