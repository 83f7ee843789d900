"""One prepared device check (issue 15.4): a paper-size MART iteration, a 3D PIV pair of
400×400×240 volumes with the paper's Table 2 windows, and one surface frame (29 MP raw → 81
views → points), each printed with the device, its time and a memory-traffic bound.

    python benchmarks/gpu.py [--tiny] [--only mart,piv,surface]

``--tiny`` runs everything at a tiny size in seconds (CPU included; ``tests/test_gpu_dry_run.py``).
Chunk sizes follow the device memory (``memory_stats()["bytes_limit"]`` where the backend has
it, else the host's): the MART canvases of many-view projections get 1/16 of it, 3D PIV windows
are cut in batches that fit 1/8 of it. Bound = bytes that must move / the device copy rate
measured here (a jitted ``x * 1`` of 256 MiB, read + write); the MART bytes are those of
``tomo.traffic_bound``, PIV's the window stacks of both volumes per pass (cut, FFT in and out),
the surface frame's the raw frame and the views it is decoded into.

Output: one ``device:`` line, then one ``<task>: <seconds> s; bound <seconds> s → <ratio>×``
line per task (the lines the dry-run test checks).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import measure


def device_memory() -> int:
    """Bytes of memory of the default device (host memory for a backend without stats)."""
    stats = jax.devices()[0].memory_stats() or {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"])
    import psutil

    return int(psutil.virtual_memory().total)


def device_bandwidth(n_bytes: int) -> float:
    """Copy rate of the default device, bytes/s (read + write), best of 5."""
    x = jnp.ones(n_bytes // 4, jnp.float32)
    f = jax.jit(lambda a: a * 1.0001)
    jax.block_until_ready(f(x))
    best = min(
        (lambda t0: (jax.block_until_ready(f(x)), time.perf_counter() - t0)[1])(time.perf_counter())
        for _ in range(5)
    )
    return 2 * x.nbytes / best


def line(task: str, seconds: float, nbytes: float, rate: float, extra: str = "") -> dict:
    """Print one task's line; return {"task", "seconds", "bytes", "bound"} (s, bytes, s)."""
    bound = nbytes / rate
    print(
        f"{task}: {seconds:.4g} s; bound {bound:.3g} s → {seconds / bound:.1f}×{extra}", flush=True
    )
    return {"task": task, "seconds": seconds, "bytes": nbytes, "bound": bound}


def bench_mart(tiny: bool, rate: float, memory: int) -> dict:
    from tomo import setup, traffic_bound

    import lffsi_jax.flow._project as project
    from lffsi_jax.flow import mart

    project.CANVAS_BYTES = max(1 << 24, memory // 16)
    if tiny:
        _, _, geom, views = setup((32, 32), (16, 32, 32), 3, n_particles=40)
        block = 3
    else:
        _, _, geom, views = setup(
            (942, 628), (240, 400, 400), 9, n_particles=7944, pitch=0.0385, voxel=0.1
        )
        block = 9
    t, _ = measure(
        lambda: mart(geom, views, iterations=1, views_per_block=block, init="uniform").volume,
        repeat=1 if not tiny else 2,
    )
    nbytes, _ = traffic_bound(geom)
    return line(
        f"mart {geom.vol_shape[::-1]} voxels, {geom.n_views} views of "
        f"{geom.view_shape[1]}×{geom.view_shape[0]}, one iteration + uniform init",
        t.wall,
        nbytes,
        rate,
        f" (first call {t.first:.3g} s)",
    )


def bench_piv(tiny: bool, rate: float, memory: int) -> dict:
    from lffsi_jax.correlate import PIVSettings, window_grid
    from lffsi_jax.flow import VolumeGrid, particle_volume, volume_piv

    shape = (24, 32, 32) if tiny else (240, 400, 400)
    windows, overlaps = ((16,), (8,)) if tiny else ((64, 48, 32, 32), (32, 24, 16, 16))
    grid = VolumeGrid(np.zeros(3), 0.1, shape)
    rng = np.random.default_rng(0)
    n = int(0.02 * np.prod(shape) / 8)  # ≈ 0.0025 particles per voxel
    pos = rng.uniform(0.05, 0.95, (n, 3)) * (np.array(shape[::-1]) - 1) * 0.1
    shift = np.array([0.13, -0.07, 0.05])  # mm: 1.3, -0.7, 0.5 voxels (x, y, z)
    va = particle_volume(grid, jnp.asarray(pos, jnp.float32))
    vb = particle_volume(grid, jnp.asarray(pos + shift, jnp.float32))
    grids = [window_grid(shape, w, o) for w, o in zip(windows, overlaps, strict=True)]
    per_window = 16 * max(
        w**3 for w in windows
    )  # both windows, spectra, map: ≈ 4 float32 copies each
    batch = max(1, int(memory // 8 // per_window))
    # on CPU None picks cache-sized chunks (correlate.auto_window_batch); elsewhere memory decides
    cpu = jax.default_backend() == "cpu"
    batch = None if cpu or batch >= max(g.n_windows for g in grids) else batch
    s = PIVSettings(windows=windows, overlaps=overlaps, unbias=False, window_batch=batch)
    t, f = measure(lambda: volume_piv(va, vb, grid, settings=s).velocity)
    err = np.asarray(f) - shift
    nbytes = sum(2 * 3 * 4 * g.n_windows * int(np.prod(g.window)) for g in grids)
    return line(
        f"piv3d {shape[::-1]} voxels, windows {windows}",
        t.wall,
        nbytes,
        rate,
        f" ({np.prod(f.shape[:3])} vectors, RMS {np.sqrt(np.mean(err**2)) / 0.1:.3f} voxel, "
        f"window batch {batch}, first call {t.first:.3g} s)",
    )


def bench_surface(tiny: bool, rate: float) -> dict:
    from surface_frame import table1_case

    from lffsi_jax.structure import reconstruct_frame

    cam, cal, settings, raw = table1_case(tiny)
    t, _ = measure(
        lambda: reconstruct_frame(raw, cal, settings, jax.random.key(0)).xyz,
        repeat=1 if not tiny else 2,
    )
    n_views = len(settings.uv)
    nbytes = raw.nbytes + 4 * n_views * cam.lattice.n_s * cam.lattice.n_t
    return line(
        f"surface frame {cam.width_px}×{cam.height_px} px raw → {n_views} views of "
        f"{cam.lattice.n_s}×{cam.lattice.n_t} → points",
        t.wall,
        nbytes,
        rate,
        f" (first call {t.first:.3g} s)",
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="tiny sizes, seconds on a CPU (dry run)")
    ap.add_argument(
        "--only", default="mart,piv,surface", help="comma-separated subset of mart,piv,surface"
    )
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    memory = device_memory()
    rate = device_bandwidth(1 << (24 if args.tiny else 28))
    print(
        f"device: {dev.platform} {dev.device_kind}, {memory / 2**30:.1f} GiB, copy rate "
        f"{rate / 1e9:.1f} GB/s, JAX {jax.__version__}",
        flush=True,
    )
    tasks = set(args.only.split(","))
    if "mart" in tasks:
        bench_mart(args.tiny, rate, memory)
    if "piv" in tasks:
        bench_piv(args.tiny, rate, memory)
    if "surface" in tasks:
        bench_surface(args.tiny, rate)


if __name__ == "__main__":
    main()
