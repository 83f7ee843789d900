"""Shared benchmark helpers: one timing method for both sides of every comparison.

Every benchmark times ours and the peer with :func:`measure` (the same warm-up, repeats and
statistic), prints both with :func:`report` (the ratio, and the hardware bound where one is
given), and names the machine with :func:`machine`. :func:`bandwidth` measures the memory copy
rate of this machine in the same run, for memory-bound kernels.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import resource
import statistics
import subprocess
import threading
import time

import jax
import numpy as np

from lffsi_jax import use_host_cores

# as `lffsi` runs: JAX's CPU split into one device per core (JAX_NUM_CPU_DEVICES=1: one device)
use_host_cores()


def machine() -> str:
    """One line: CPU model, cores, load, JAX version and backend (device name on a GPU)."""
    try:
        model = next(
            line.split(":", 1)[1].strip()
            for line in subprocess.run(
                ["lscpu"], capture_output=True, text=True
            ).stdout.splitlines()
            if line.startswith("Model name")
        )
    except (StopIteration, FileNotFoundError):
        model = platform.processor() or "unknown CPU"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    dev = jax.devices()[0]
    backend = (
        f"cpu, {jax.device_count()} devices"
        if dev.platform == "cpu"
        else f"{dev.platform}: {dev.device_kind}"
    )
    return (
        f"{model}, {os.cpu_count()} cores, load {load:.1f}, Python {platform.python_version()}, "
        f"JAX {jax.__version__} ({backend})"
    )


@dataclasses.dataclass(frozen=True)
class Timing:
    """Seconds of one measured callable: ``first`` call (compilation included), then the
    ``statistic`` (median) of ``repeat`` warm calls in wall and CPU time, and their spread."""

    first: float
    wall: float
    cpu: float
    wall_min: float
    wall_max: float
    repeat: int


def measure(fn, *args, warmup: int = 1, repeat: int = 3) -> tuple[Timing, object]:
    """Time ``fn(*args)``: ``warmup`` untimed-for-the-statistic calls (the first is reported as
    ``first``), then ``repeat`` timed calls; JAX outputs are waited for. Returns (Timing, result).

    Use the same ``warmup`` and ``repeat`` for ours and the peer.
    """
    first = float("nan")
    out = None
    for i in range(max(warmup, 0)):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        if i == 0:
            first = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(max(repeat, 1)):
        c0, t0 = time.process_time(), time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    if warmup == 0:
        first = walls[0]
    return _timing(first, walls, cpus), out


def _timing(first: float, walls: list[float], cpus: list[float]) -> Timing:
    return Timing(
        first, statistics.median(walls), statistics.median(cpus), min(walls), max(walls), len(walls)
    )


def measure_interleaved(*calls, warmup: int = 1, repeat: int = 3) -> list[tuple[Timing, object]]:
    """Time several callables alternately: each ``call`` is ``(fn, *args)``; after ``warmup``
    rounds (every callable once per round; the first reported as ``first``), ``repeat`` timed
    rounds call each once in turn, so ours and the peer see the same load. Returns one
    (Timing, last result) per call, medians of wall and CPU time. ``repeat`` is raised to 3."""
    n = len(calls)
    first, outs = [float("nan")] * n, [None] * n
    walls, cpus = [[] for _ in calls], [[] for _ in calls]
    for r in range(max(warmup, 0)):
        for i, (fn, *args) in enumerate(calls):
            t0 = time.perf_counter()
            outs[i] = jax.block_until_ready(fn(*args))
            if r == 0:
                first[i] = time.perf_counter() - t0
    for _ in range(max(repeat, 3)):
        for i, (fn, *args) in enumerate(calls):
            c0, t0 = time.process_time(), time.perf_counter()
            outs[i] = jax.block_until_ready(fn(*args))
            walls[i].append(time.perf_counter() - t0)
            cpus[i].append(time.process_time() - c0)
    return [(_timing(first[i], walls[i], cpus[i]), outs[i]) for i in range(n)]


def timed(fn, *args, repeat: int = 3):
    """(first-call seconds, median warm seconds, result): :func:`measure` with one warm-up."""
    t, out = measure(fn, *args, warmup=1, repeat=repeat)
    return t.first, t.wall, out


def report(
    name: str,
    ours: Timing,
    peer: Timing | None = None,
    *,
    peer_name: str = "peer",
    bound_s: float | None = None,
    unit_count: float | None = None,
    unit: str = "",
) -> str:
    """One printed line: ours (wall and CPU), the peer, ours/peer speed-up, and ours over the
    hardware bound; returns it."""
    parts = [f"{name}: ours {ours.wall:.4g} s (cpu {ours.cpu:.4g} s, first {ours.first:.3g} s)"]
    if unit_count:
        parts.append(f"{unit_count / ours.wall:.4g} {unit}/s")
    if peer is not None:
        parts.append(
            f"{peer_name} {peer.wall:.4g} s (cpu {peer.cpu:.4g} s) → speed-up "
            f"{peer.wall / ours.wall:.2f}× wall, {peer.cpu / max(ours.cpu, 1e-12):.2f}× cpu"
        )
    if bound_s is not None:
        parts.append(f"bound {bound_s:.3g} s → {ours.wall / bound_s:.2f}× the bound")
    line = "; ".join(parts)
    print(line, flush=True)
    return line


def bandwidth(n_bytes: int = 1 << 28, threads: int | None = None, repeat: int = 5) -> float:
    """Memory copy bandwidth of this machine, bytes/s (read + write counted), from ``threads``
    (default: all cores) copying disjoint halves of a ``n_bytes`` array in parallel (NumPy
    releases the GIL in ``copyto``); the best of ``repeat``."""
    threads = threads or os.cpu_count() or 1
    a = np.ones(n_bytes // 8, np.float64)
    b = np.empty_like(a)
    parts = np.array_split(np.arange(a.size), threads)
    spans = [(p[0], p[-1] + 1) for p in parts if p.size]

    def copy(lo, hi):
        np.copyto(b[lo:hi], a[lo:hi])

    best = float("inf")
    for _ in range(repeat):
        ts = [threading.Thread(target=copy, args=s) for s in spans]
        t0 = time.perf_counter()
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        best = min(best, time.perf_counter() - t0)
    return 2 * a.nbytes / best


def peak_rss_gb() -> float:
    """Peak resident memory of this process so far, GB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
