"""POD benchmark: ours (randomized SVD, method of snapshots) vs numpy.linalg.svd, sklearn's
randomized_svd and a NumPy method of snapshots, on the same float32 snapshot matrix.

    python benchmarks/pod.py [--small] [--sizes 500x512x512 1000x942x628] [--k 10] [--skip-dense]
    python benchmarks/pod.py --ooc 8        # + out-of-core separation of an 8 GB stack on disk

Every method runs in its own subprocess (the matrix is loaded from a .npy in a temp dir), so its
peak RSS (``ru_maxrss``) is measured fairly; "RSS over data" subtracts the RSS after loading.
Accuracy: max relative error of the top-k singular values against a float64 method-of-snapshots
truth. Every method, ours and the peers, is timed by ``_common.measure`` (the first call, then
the median of 3 warm calls); sklearn's randomized_svd gets our oversampling (10) and power
iterations (1, or N for the ``_qN`` rows).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

OVERSAMPLE, POWER_ITERS = 5, 1  # the library's defaults (3 passes of block Krylov)


def make_data(n: int, h: int, w: int, seed: int = 0, frames: slice | None = None) -> np.ndarray:
    """Surface-like low-rank part (mean + 8 sinusoidal modes, amplitudes 40 … 4) + 1 % bright
    particles + unit noise, float32 ``(n, h*w)`` (rows ``frames``): 9 signal modes above a
    random bulk (σ₉/σ₁₀ ≈ 2 at 200×256²)."""
    rng = np.random.default_rng(seed)
    p = h * w
    modes = rng.standard_normal((8, p), dtype=np.float32)
    phase = rng.random(8)
    t = np.arange(n)[frames or slice(None)]
    amp = np.geomspace(40.0, 4.0, 8)[:, None] * np.sin(
        np.outer(np.arange(1, 9), 2 * np.pi * t / 97.0) + phase[:, None]
    )
    out = np.empty((t.size, p), np.float32)
    for j, ti in enumerate(t):
        r = np.random.default_rng([seed, int(ti)])
        f = 100.0 + (amp[:, j].astype(np.float32) @ modes)
        idx = r.integers(0, p, p // 100)
        f[idx] += 200.0
        f += r.standard_normal(p, dtype=np.float32)
        out[j] = f
    return out


def machine() -> str:
    import jax

    cpu = "?"
    try:
        cpu = next(
            line.split(":", 1)[1].strip()
            for line in open("/proc/cpuinfo")
            if line.startswith("model name")
        )
    except (OSError, StopIteration):
        pass
    versions = f"Python {platform.python_version()}, NumPy {np.__version__}, JAX {jax.__version__}"
    return f"{cpu}, {os.cpu_count()} cores, {versions}"


def hardware_rates() -> tuple[float, float]:
    """(memory bandwidth GB/s of a 512 MB NumPy copy, float32 GEMM GFLOP/s of a 2048³ matmul)."""
    a = np.ones(2**27, np.float32)
    b = np.empty_like(a)
    np.copyto(b, a)
    t = min(_timed(lambda: np.copyto(b, a)) for _ in range(3))
    bw = 2 * a.nbytes / t / 1e9
    m = np.random.default_rng(0).random((2048, 2048), dtype=np.float32)
    m @ m
    tf = min(_timed(lambda: m @ m) for _ in range(3))
    return bw, 2 * 2048**3 / tf / 1e9


def _timed(f) -> float:
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


# ---------------------------------------------------------------- child: run one method
def peak_rss_mb() -> float:
    """This process's peak resident set, MB (VmHWM: ru_maxrss would include the parent's, which is
    kept over exec)."""
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def load_aligned(path: str) -> np.ndarray:
    """The .npy matrix read straight into a 64-byte-aligned buffer (``np.load`` gives 16-byte
    alignment, and JAX on CPU copies a misaligned host array at each jitted use: measured
    +1.0 GB for 0.5 GB of data, against +0.08 GB aligned). The same array for every method."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        shape, fortran, dtype = (
            np.lib.format.read_array_header_1_0(f)
            if version == (1, 0)
            else np.lib.format.read_array_header_2_0(f)
        )
        count = int(np.prod(shape))
        buf = np.empty(count + 64 // dtype.itemsize, dtype)  # a float32 view of bytes is copied
        start = (-buf.ctypes.data % 64) // dtype.itemsize
        x = buf[start : start + count]
        f.readinto(memoryview(x))
    return x.reshape(shape, order="F" if fortran else "C")


def child(method: str, path: str, k: int) -> dict:
    """Time one method with ``_common.measure`` (1 warm-up, 3 timed calls, median): the same for
    ours and every peer; rSVD peers use our oversampling and power iterations."""
    x = load_aligned(path)
    rss_data = peak_rss_mb()
    from _common import measure

    out: dict = {"method": method}
    if method.startswith("ours"):
        import jax

        from lffsi_jax.separate import pod

        q = int(method.split("_q")[1]) if "_q" in method else POWER_ITERS
        if method.startswith("ours_stream"):  # host blocks through the out-of-core passes
            from lffsi_jax.separate import pod_stream

            stack = x.reshape(x.shape[0], 1, -1)  # (frames, 1, pixels): no device copy of X
            kw = dict(rank=k, method="rsvd", oversample=OVERSAMPLE, power_iters=q, progress=False)
            f = lambda: pod_stream(stack, key=jax.random.key(0), **kw).sigma  # noqa: E731
        elif method.startswith("ours_rsvd"):  # the public entry point: X used in place
            kw = dict(rank=k, method="rsvd", oversample=OVERSAMPLE, power_iters=q)
            f = lambda: pod(x, key=jax.random.key(0), **kw).sigma  # noqa: E731
        else:
            f = lambda: pod(x, method="snapshots", block_size=8192).sigma  # noqa: E731
    elif method == "numpy_svd":
        f = lambda: np.linalg.svd(x, full_matrices=False, compute_uv=True)[1]  # noqa: E731
    elif method.startswith("sklearn_randomized"):
        from sklearn.utils.extmath import randomized_svd

        q = int(method.split("_q")[1]) if "_q" in method else POWER_ITERS
        f = lambda: randomized_svd(x, k, n_oversamples=OVERSAMPLE, n_iter=q, random_state=0)[1]  # noqa: E731
    elif method == "numpy_snapshots":

        def f():
            lam = np.linalg.eigh(x @ x.T)[0]
            return np.sqrt(np.maximum(lam[::-1], 0))
    elif method == "truth":
        n = x.shape[0]
        c = np.zeros((n, n))
        for p0 in range(0, x.shape[1], 16384):
            b = x[:, p0 : p0 + 16384].astype(np.float64)
            c += b @ b.T
        s = np.sqrt(np.maximum(np.linalg.eigvalsh(c)[::-1][:k], 0))
        return {"method": method, "sigma": [float(v) for v in s], "seconds": 0.0}
    else:
        raise ValueError(method)
    t, s = measure(f, warmup=1, repeat=3)
    out.update(seconds=t.wall, first_call=t.first, cpu=t.cpu, spread=(t.wall_min, t.wall_max))
    out["sigma"] = [float(v) for v in np.asarray(s, np.float64)[:k]]
    out["rss_mb"] = peak_rss_mb()
    out["rss_data_mb"] = rss_data
    return out


def run_child(args: list[str], timeout: float = 3600) -> dict:
    r = subprocess.run(
        [sys.executable, __file__, "--child", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-2000:])
    return json.loads(r.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------- in-memory comparison
def bench_size(n, h, w, k, methods, tmp, bw, gflops) -> list[str]:
    path = str(Path(tmp) / f"x_{n}_{h}_{w}.npy")
    t0 = time.perf_counter()
    np.save(path, make_data(n, h, w))
    print(
        f"\n## {n} frames × {h}×{w} px float32 ({n * h * w * 4 / 1e9:.2f} GB); data made in "
        f"{time.perf_counter() - t0:.0f} s",
        flush=True,
    )
    truth = np.array(run_child(["truth", path, str(k)])["sigma"])
    rows, res = [], {}
    for m in methods:
        r = run_child([m, path, str(k)])
        res[m] = r
        err = float(np.max(np.abs(np.array(r["sigma"]) / truth - 1)))
        extra = f" (first call {r['first_call']:.2f} s)" if "first_call" in r else ""
        extra += f" cpu {r['cpu']:.3f} s" if "cpu" in r else ""
        print(
            f"{m:20s} {r['seconds']:8.3f} s{extra:40s} peak RSS {r['rss_mb']:7.0f} MB "
            f"(over data {r['rss_mb'] - r['rss_data_mb']:6.0f} MB)  top-{k} σ rel err {err:.1e}",
            flush=True,
        )
        rows.append(
            (
                m,
                r["seconds"],
                r.get("first_call"),
                r["rss_mb"],
                r["rss_mb"] - r["rss_data_mb"],
                err,
                r.get("cpu"),
            )
        )
    os.unlink(path)
    p, width = h * w, min(k + OVERSAMPLE, n)
    passes, big = POWER_ITERS + 2, min((POWER_ITERS + 2) * width, n)  # last pass: all of K
    flops = (POWER_ITERS + 1) * 4 * n * p * width + 2 * n * p * big + 2 * p * big**2
    t_bw, t_fl = passes * n * p * 4 / (bw * 1e9), flops / (gflops * 1e9)
    bound = passes * max(n * p * 4 / (bw * 1e9), flops / passes / (gflops * 1e9))
    print(
        f"bound for ours_rsvd (q = {POWER_ITERS}, l = {width}, last pass {big} columns): "
        f"{passes} passes × {n * p * 4 / 1e9:.2f} GB at {bw:.1f} "
        f"GB/s = {t_bw:.3f} s; {flops / 1e9:.1f} GFLOP at {gflops:.0f} GFLOP/s = "
        f"{t_fl:.3f} s → bound {bound:.3f} s",
        flush=True,
    )
    snap_fl = 2 * n * n * p
    print(
        f"bound for ours_snapshots: 1 pass {n * p * 4 / (bw * 1e9):.3f} s; {snap_fl / 1e9:.0f} "
        f"GFLOP = {snap_fl / (gflops * 1e9):.3f} s (NumPy's syrk needs half: "
        f"{snap_fl / 2e9 / gflops:.3f} s)"
    )
    if "ours_rsvd" in res:
        ours = res["ours_rsvd"]["seconds"]
        others = {m: res[m]["seconds"] for m in res if not m.startswith("ours")}
        if others:
            fastest = min(others, key=others.get)
            print(
                f"ours_rsvd / fastest peer ({fastest}) = {ours / others[fastest]:.2f}; ours_rsvd / "
                f"bound = {ours / bound:.2f}"
            )
    if "ours_snapshots" in res and "numpy_snapshots" in res:
        o, p_ = res["ours_snapshots"]["seconds"], res["numpy_snapshots"]["seconds"]
        print(
            f"ours_snapshots / numpy_snapshots = {o / p_:.2f} (same "
            "measure: 1 warm-up, median of 3)"
        )
    table = [
        f"\n### {n}×{h}×{w} float32, top-{k}\n",
        "| method | s (median of 3) | cpu s | first call s | peak RSS MB | RSS over "
        "data MB | top-k σ rel. err |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for m, s, fc, rss, over, err, cpu in rows:
        table.append(
            f"| {m} | {s:.3f} | {cpu:.3f} | {fc:.2f} | {rss:.0f} | {over:.0f} | {err:.1e} |"
        )
    table.append(
        f"\nbound for ours_rsvd ({passes} passes, l = {width}): {bound:.3f} s "
        f"(bandwidth {bw:.1f} GB/s, GEMM {gflops:.0f} GFLOP/s)"
    )
    return table


# ---------------------------------------------------------------- out-of-core
def ooc_child(path: str, out: str) -> dict:
    import jax

    from lffsi_jax.separate import separate_stream

    t0 = time.perf_counter()
    r = separate_stream(path, out, key=jax.random.key(0), progress=False)
    return {
        "seconds": time.perf_counter() - t0,
        "k": r.k,
        "method": r.pod.method,
        "block": r.block_size,
        "rss_mb": peak_rss_mb(),
    }


def bench_ooc(gb: float, tmp_root: str) -> list[str]:
    n = 1000
    side = int(np.sqrt(gb * 1e9 / (2 * n)))  # uint16 frames, like a camera's
    tmp = tempfile.mkdtemp(dir=tmp_root, prefix="pod_ooc_")
    try:
        path = os.path.join(tmp, "stack.npy")
        mm = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint16, shape=(n, side, side))
        t0 = time.perf_counter()
        for i0 in range(0, n, 50):
            blk = make_data(n, side, side, frames=slice(i0, i0 + 50))
            mm[i0 : i0 + 50] = (
                np.clip(blk * 100, 0, 65535).astype(np.uint16).reshape(-1, side, side)
            )
            mm.flush()
        del mm
        size = os.path.getsize(path) / 1e9
        print(
            f"\n## out-of-core: {n}×{side}×{side} uint16 = {size:.2f} GB on disk (written in "
            f"{time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
        r = subprocess.run(
            [sys.executable, __file__, "--ooc-child", path, os.path.join(tmp, "out")],
            capture_output=True,
            text=True,
            timeout=7200,
        )
        if r.returncode != 0:
            raise RuntimeError(r.stderr[-2000:])
        res = json.loads(r.stdout.strip().splitlines()[-1])
        print(
            f"separate_stream: {res['seconds']:.0f} s, method {res['method']}, K = {res['k']}, "
            f"block {res['block']} px, peak RSS {res['rss_mb']:.0f} MB (goal < 2048 MB)",
            flush=True,
        )
        return [
            f"\n### out-of-core {n}×{side}×{side} uint16, {size:.2f} GB (.npy on disk)\n",
            f"separate_stream (auto method = {res['method']}, K = {res['k']} by "
            f"`mendez`): {res['seconds']:.0f} s, peak RSS {res['rss_mb']:.0f} MB, "
            "surface + particle uint16 stacks written",
        ]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--small", action="store_true", help="quick run: 200×256×256")
    ap.add_argument("--sizes", nargs="*", default=["500x512x512", "1000x942x628"])
    ap.add_argument(
        "--k", type=int, default=9, help="top-k compared (the data have 9 signal modes)"
    )
    ap.add_argument("--skip-dense", action="store_true", help="skip numpy.linalg.svd")
    ap.add_argument("--methods", nargs="*", default=None, help="run only these methods")
    ap.add_argument(
        "--ooc", type=float, default=0.0, help="also separate an out-of-core stack of this many GB"
    )
    ap.add_argument("--tmp", default="/tmp", help="folder for the temporary stacks")
    ap.add_argument("--out", default=None, help="append the markdown tables to this file")
    ap.add_argument("--child", nargs=3, metavar=("METHOD", "PATH", "K"), help=argparse.SUPPRESS)
    ap.add_argument("--ooc-child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child[0], a.child[1], int(a.child[2]))))
        return
    if a.ooc_child:
        print(json.dumps(ooc_child(*a.ooc_child)))
        return
    print(machine())
    bw, gflops = hardware_rates()
    print(f"memory bandwidth (NumPy copy) {bw:.1f} GB/s; float32 GEMM {gflops:.0f} GFLOP/s")
    sizes = ["200x256x256"] if a.small else a.sizes
    methods = [
        "ours_rsvd",
        "ours_rsvd_q2",
        "ours_snapshots",
        "ours_stream",
        "numpy_snapshots",
        "sklearn_randomized",
        "sklearn_randomized_q4",
    ]
    if not a.skip_dense:
        methods.append("numpy_svd")
    methods = a.methods or methods
    md = [
        f"machine: {machine()}; bandwidth {bw:.1f} GB/s, GEMM {gflops:.0f} GFLOP/s; "
        f"ours_rsvd: oversample {OVERSAMPLE}, power_iters {POWER_ITERS} ({POWER_ITERS + 2} passes)"
    ]
    with tempfile.TemporaryDirectory(dir=a.tmp, prefix="pod_bench_") as tmp:
        for s in sizes:
            n, h, w = (int(v) for v in s.split("x"))
            md += bench_size(n, h, w, a.k, methods, tmp, bw, gflops)
    if a.ooc:
        md += bench_ooc(a.ooc, a.tmp)
    if a.out:
        with open(a.out, "a") as f:
            f.write("\n".join(md) + "\n")


if __name__ == "__main__":
    main()
