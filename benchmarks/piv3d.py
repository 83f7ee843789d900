"""3D PIV correlation: batched window pairs per second vs batched SciPy FFT correlation, and
piv3d end to end.

Usage: python benchmarks/piv3d.py [--small]

Window pairs of 32³ voxels: ours = one jitted call (batched rfftn/irfftn, normalisation,
integer peak + 3-point Gaussian per axis, peak ratio); peer = the same with ``scipy.fft`` on all
windows at once (one batched rfftn/irfftn over the stack, ``workers=-1``, vectorised argmax and
3-point Gaussian fit). Both are timed by ``_common.measure`` (one warm-up, median of 3). Then
piv3d on a particle volume pair (2 passes of 32³ windows, 50 % overlap) with its accuracy
against the imposed shift.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.fft as sfft

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, measure, report

from lffsi_jax.correlate import correlate_windows, find_peaks, piv3d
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="fewer pairs, smaller volume")
    args = ap.parse_args()
    print(machine())
    rng = np.random.default_rng(0)
    n = 256 if args.small else 1024
    shift = np.array([1.3, -0.6, 2.2])
    a, b = particle_pair((32, 32, 8 * 32), shift, rng, diameter=2.5, density=0.02)
    wa = np.stack(np.split(a, 8, axis=2))  # 8 windows of 32³ with true shift
    wb = np.stack(np.split(b, 8, axis=2))
    wa, wb = np.tile(wa, (n // 8, 1, 1, 1)), np.tile(wb, (n // 8, 1, 1, 1))
    ja, jb = jnp.asarray(wa), jnp.asarray(wb)
    f = jax.jit(lambda x, y: find_peaks(correlate_windows(x, y, ndim=3), ndim=3))
    ours, res = measure(f, ja, jb)
    peer, ref = measure(scipy_batch, wa, wb)
    report(
        f"{n} window pairs of 32³ (correlate + subpixel peak)",
        ours,
        peer,
        peer_name="SciPy batched",
        unit_count=n,
        unit="pairs",
    )
    print(f"max |ours - scipy| shift {np.nanmax(np.abs(np.asarray(res.shift) - ref)):.2e} voxel")

    size = (64, 64, 64) if args.small else (96, 96, 96)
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


if __name__ == "__main__":
    main()
