"""2D multipass PIV: lffsi_jax.correlate.piv2d vs OpenPIV windef on the same synthetic pairs.

Usage: python benchmarks/correlation.py [--small]

Pairs: Gaussian particles (d = 2 px, 0.05 per px) moved by Taylor–Green cells (3 px, 512 px
wavelength), 942×628 (one Table-1 perspective view) and 2048×2048. Both codes run 64→32→16 px
windows at 50 % overlap. Prints the median wall and process-CPU time of repeated runs with the
load average (the machine is shared: CPU time is the steadier measure), vectors per second and
RMS error against the analytic field, the batched 32×32 FFT round trip rate as the hardware
reference, and a markdown table of it all.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, measure

from lffsi_jax.correlate import piv2d
from lffsi_jax.correlate._testing import particle_pair

WINDOWS, OVERLAPS = (64, 32, 16), (32, 16, 8)


def field(p, amp=3.0, lam=512.0):
    k = 2 * np.pi / lam
    y, x = p[..., 0], p[..., 1]
    return np.stack([-amp * np.cos(k * x) * np.sin(k * y), amp * np.sin(k * x) * np.cos(k * y)], -1)


def load() -> str:
    """1-minute load average (the machine is shared: it says how contended a timing was)."""
    return f"{os.getloadavg()[0]:.2f}"


def clock(fn, repeat):
    """(median wall s, median process-CPU s, result, load average before the runs, first-call s)
    of ``repeat`` timed calls after one warm-up: ``_common.measure``, the same for both codes."""
    ld = load()
    t, out = measure(fn, warmup=1, repeat=repeat)
    return t.wall, t.cpu, out, ld, t.first


def openpiv_run(a, b):
    from openpiv import windef

    s = windef.PIVSettings()
    s.windowsizes, s.overlap, s.num_iterations = WINDOWS, OVERLAPS, len(WINDOWS)
    s.show_plot = s.save_plot = False
    with contextlib.redirect_stdout(io.StringIO()):
        return windef.simple_multipass(a, b, s)[:4]


def openpiv_rms(res, h):
    x, y, u, v = res
    t = field(np.stack([h - y, x], -1).astype(np.float64))  # OpenPIV: y up, v = -dy
    return float(np.sqrt(np.mean((-v - t[..., 0]) ** 2 + (u - t[..., 1]) ** 2) / 2)), x.size


def ours_rms(res):
    err = np.asarray(res.displacement) - field(np.asarray(res.positions, np.float64))
    return float(np.sqrt(np.mean(err**2))), int(np.prod(res.valid.shape)), float(np.mean(res.valid))


def fft_rate(n=8192, w=32, repeat=5):
    x = jnp.asarray(np.random.default_rng(0).random((n, w, w), np.float32))
    f = jax.jit(
        lambda a, b: jnp.fft.irfft2(jnp.conj(jnp.fft.rfft2(a)) * jnp.fft.rfft2(b), s=(w, w))
    )
    best, _, _, _, _ = clock(lambda: jax.block_until_ready(f(x, x)), repeat)
    return n / best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="942×628 only, fewer repeats")
    ap.add_argument(
        "--repeat", type=int, default=None, help="timed runs per code (median reported)"
    )
    args = ap.parse_args()
    print(machine())
    sizes = [(628, 942)] if args.small else [(628, 942), (2048, 2048)]
    repeat = args.repeat or (3 if args.small else 5)
    print(f"batched FFT round trip 32×32: {fft_rate():,.0f} pairs/s (load {load()})")
    print(f"median of {repeat} runs; load = 1-min load average before the runs (2 cores)")
    rows = []
    rng = np.random.default_rng(0)
    for h, w in sizes:
        a, b = particle_pair((h, w), field, rng)
        ja, jb = jnp.asarray(a), jnp.asarray(b)
        print(f"\n{w}×{h} pair, windows {WINDOWS}, overlaps {OVERLAPS}")
        ow, oc, ores, old, _ = clock(lambda: openpiv_run(a, b), repeat)  # noqa: B023
        orms, on = openpiv_rms(ores, h)
        print(
            f"  OpenPIV windef     : {ow:7.3f} s wall, {oc:6.3f} s CPU, {on / ow:9,.0f} vectors/s, "
            f"RMS {orms:.4f} px (load {old})"
        )
        rows.append(
            f"| {w}×{h} | OpenPIV windef | {old} | {ow:.3f} | {oc:.3f} | "
            f"{on / ow:,.0f} | {orms:.4f} | – |"
        )
        for label, kw in [
            ("ours (default)", {}),
            ("ours (median thr 3)", {"median_threshold": 3.0}),
        ]:
            run = lambda kw=kw: jax.block_until_ready(piv2d(ja, jb, WINDOWS, OVERLAPS, **kw))  # noqa: B023, E731
            ww, wc, res, ld, compile_s = clock(run, repeat)
            rms, n, frac = ours_rms(res)
            print(
                f"  {label:19s}: {ww:7.3f} s wall, {wc:6.3f} s CPU, {n / ww:9,.0f} vectors/s, RMS "
                f"{rms:.4f} px (valid {frac:.3f}, compile+first {compile_s:.1f} s, load {ld}); "
                f"speed-up wall {ow / ww:.2f}×, CPU {oc / wc:.2f}×"
            )
            rows.append(
                f"| {w}×{h} | {label} | {ld} | {ww:.3f} | {wc:.3f} | {n / ww:,.0f} | {rms:.4f} | "
                f"{ow / ww:.2f}× / {oc / wc:.2f}× |"
            )
    print(
        "\n| pair | code | load | wall s | CPU s | vectors/s (wall) | "
        "RMS px | speed-up wall / CPU |"
    )
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
