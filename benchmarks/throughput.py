"""Throughput of a 1000-frame experiment at the paper's size (issue 15.5), per stage.

    python benchmarks/throughput.py [--frames 1000] [--pod-frames 16] [--skip-dask]

Measures on this machine, in one process (the stages of ``lffsi run`` on 29 MP Table-1 frames):
- POD separation (``separate_stack``, the default robust algorithm, all streamed passes) of a
  ``--pod-frames`` stack of 6600×4400 uint16 frames on disk, per frame; its passes read the
  stack several times, so the page-cache read rate of the same file is printed beside it;
- one surface frame (29 MP raw → 81 views → points), one paper-size MART iteration (400×400×240
  voxels, 81 views, uniform start) and one 3D PIV pair of those volumes (Table 2's windows):
  ``benchmarks/gpu.py``'s tasks, each beside its memory-traffic bound;
- the scaling of ``lffsi run``'s per-frame tasks from 1 to 2 Dask workers on the built-in case
  (``benchmarks/dask_scaling.py``), giving Amdahl's parallel fraction p.

Then prints a markdown table: seconds per frame, the projection to ``--frames`` frames, the
cost model T_N = T_1 ((1 − p) + p / N) for N workers (the per-frame tasks;
POD stays one streamed pass), and a one-GPU model (each stage's bytes at
``--gpu-bandwidth`` with the efficiency against the bound measured here; a model, not a
measurement). A volume is ``--mart-iterations`` iterations of the measured one.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import gpu
from _common import machine


def pod_per_frame(n_frames: int, shape=(4400, 6600)) -> tuple[float, float]:
    """(seconds per frame of ``separate_stack``, page-cache read rate of the stack in GB/s)."""
    from lffsi_jax.separate import SeparateSettings, separate_stack

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.npy"
        stack = np.lib.format.open_memmap(path, "w+", np.uint16, (n_frames, *shape))
        base = rng.integers(200, 3000, shape, dtype=np.uint16)
        for i in range(n_frames):
            frame = np.roll(base, 3 * i, axis=1).astype(np.int32)
            dots = rng.random(shape) < 2e-4
            stack[i] = np.clip(frame + 1000 * dots, 0, 4095).astype(np.uint16)
        stack.flush()
        del stack
        t0 = time.perf_counter()
        total = float(np.load(path, mmap_mode="r").sum(dtype=np.float64))
        read = path.stat().st_size / (time.perf_counter() - t0) / 1e9
        assert total > 0
        t0 = time.perf_counter()
        separate_stack(path, SeparateSettings(), Path(tmp) / "out", progress=False)
        return (time.perf_counter() - t0) / n_frames, read


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000, help="frames of the projected experiment")
    ap.add_argument("--pod-frames", type=int, default=16, help="frames of the measured POD stack")
    ap.add_argument("--mart-iterations", type=int, default=8, help="MART iterations per volume")
    ap.add_argument("--gpu-bandwidth", type=float, default=3.35e12, help="bytes/s (H100 SXM)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    ap.add_argument("--skip-dask", action="store_true", help="no 1→2 worker measurement")
    ap.add_argument("--tiny", action="store_true", help="tiny sizes: a smoke run in seconds")
    args = ap.parse_args(argv)
    print(f"machine: {machine()}", flush=True)
    rate = gpu.device_bandwidth(1 << 28)
    memory = gpu.device_memory()
    print(f"copy rate {rate / 1e9:.1f} GB/s", flush=True)

    pod_s, read_gbs = pod_per_frame(args.pod_frames, (64, 96) if args.tiny else (4400, 6600))
    print(f"pod: {pod_s:.3g} s per frame ({args.pod_frames} frames; read {read_gbs:.2f} GB/s)")
    surface = gpu.bench_surface(args.tiny, rate)
    mart = gpu.bench_mart(args.tiny, rate, memory)
    piv = gpu.bench_piv(args.tiny, rate, memory)

    p = float("nan")
    if not args.skip_dask:
        import dask_scaling

        rows = dask_scaling.scaling(None, (1, 2))
        for name, t, _ in rows:
            print(f"dask: {name}: {t:.1f} s")
        p = dask_scaling.parallel_fraction(rows)
        print(f"dask: parallel fraction p = {p:.2f}")

    it = args.mart_iterations
    stages = [
        ("POD separation (robust, streamed)", pod_s, None),
        ("surface frame (81 views → points)", surface["seconds"], surface),
        (f"MART volume ({it} iterations)", it * mart["seconds"], mart),
        ("3D PIV pair (64→48→32→32)", piv["seconds"], piv),
    ]
    total = sum(s for _, s, _ in stages)
    # Amdahl's model only for a measured 0 ≤ p ≤ 1 (else, e.g. 2 workers on 2 cores slower than
    # one: each compiles its own programs on the cores XLA already uses, p = 1: ideal columns)
    pp = p if 0.0 <= p <= 1.0 else 1.0
    cols = [n for n in args.workers if n > 1]
    head = " | ".join(f"{n} workers, h" for n in cols)
    n = args.frames
    print(f"\n| stage | s / frame (2 cores) | {n} frames, h | {head} | one GPU, h (model) |")
    print("|---|---:|---:|" + "---:|" * len(cols) + "---:|")
    for name, s, task in stages:
        hours = s * args.frames / 3600
        p_stage = 0.0 if task is None else pp  # POD is one streamed pass, not per-frame tasks
        scaled = " | ".join(f"{hours * ((1 - p_stage) + p_stage / n):.2f}" for n in cols)
        if task is None:
            gpu_h = "–"
        else:
            scale = (it if "MART" in name else 1) * task["bytes"] / args.gpu_bandwidth
            gpu_h = f"{scale * task['seconds'] / task['bound'] * args.frames / 3600:.3f}"
        print(f"| {name} | {s:.3g} | {hours:.2f} | {scaled} | {gpu_h} |")
    hours = total * args.frames / 3600
    pod_h = pod_s * args.frames / 3600
    scaled = " | ".join(f"{pod_h + (hours - pod_h) * ((1 - pp) + pp / n):.2f}" for n in cols)
    print(f"| **all stages** | {total:.3g} | {hours:.2f} | {scaled} | |")
    print(f"\nparallel fraction p = {p:.2f} (1 → 2 Dask workers, built-in case); model: {pp:.2f}")


if __name__ == "__main__":
    main()
