"""MART per-iteration time and memory: matrix-free ``lffsi_jax.flow.mart`` vs the issue-14
kernel (``mart_reference.py``) and a SciPy sparse-matrix MART with precomputed bilinear
weights, on the same volume and views; then one MART iteration at the paper's size
(400×400×240 voxels, 81 views of 942×628) in a fresh process, beside the memory-traffic bound.

    python benchmarks/tomo.py [--small] [--skip-paper] [--quick] [--slab 24]
        [--out benchmarks/results/tomo.json]

Reference (issue 6): 128×128×64 voxels, 81 views of 64×64: sparse ≈ 0.34 s/iteration, 3.5 GB
of stored weights. Goals: ≥ 2× faster per iteration, ≥ 10× less memory (issue 6); ≥ 20× SciPy
sparse, paper size ≤ 3× the memory-traffic bound, peak RSS ≤ 4 GB (issue 15.1).

Bound (issue 15.1): a bilinear update of a view-pixel footprint moves 6 B on average (forward:
read + write the canvas, 8 B; back: read it, 4 B), and a sweep makes ``2·nz·K·Hq·Wq`` of them
(``Hq × Wq`` the slice footprint). The uniform start needs ``Σ I`` and ``Σ A 1``; ``Σ A 1`` is
now a closed form (``flow/_uniform.py``), so the timed call's bound adds one read of the views
(4 B per view pixel), no longer a projection (1.5×, the bound of the earlier runs).
Bound = bytes / ``_common.bandwidth()`` measured in the same process.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import bandwidth, machine, measure, measure_interleaved, report


def traffic_bound(geom, iterations: int = 1, init: bool = True) -> tuple[float, float]:
    """(bytes, seconds) of the issue-15.1 memory-traffic bound of a timed MART call (``init``:
    the uniform start, one read of the views)."""
    nz = geom.vol_shape[0]
    updates = nz * geom.n_views * geom.q_shape[0] * geom.q_shape[1] * 2 * iterations
    nbytes = 6.0 * updates + (4.0 * geom.n_views * np.prod(geom.view_shape) if init else 0.0)
    return nbytes, nbytes / bandwidth()


def uniform_start(geom, views) -> dict:
    """The uniform start's scale: ours (``Σ A 1`` in closed form) against projecting the volume
    of ones through the kernel (the earlier way), timed alike; their relative difference."""
    import jax
    import jax.numpy as jnp

    from lffsi_jax.flow import forward_project, uniform_init

    ones = jnp.ones(geom.vol_shape, jnp.float32)
    ours, e0 = measure(jax.jit(lambda v: uniform_init(geom, v)), views, repeat=2)
    proj, a1 = measure(jax.jit(lambda v: jnp.sum(forward_project(geom, ones))), views, repeat=1)
    report("uniform start", ours, proj, peer_name="projecting the volume of ones")
    rel = abs(float(jnp.sum(views)) / float(a1) / float(e0[0, 0, 0]) - 1)
    print(f"uniform start: |closed form / projection − 1| = {rel:.1e}")
    return {"ours_s": ours.wall, "projection_s": proj.wall, "rel_diff": rel}


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def setup(n_lenslets, vol_shape, n_side, n_particles, pitch=None, seed=0, voxel=None):
    import jax
    import jax.numpy as jnp

    from lffsi_jax.flow import RayProjector, VolumeGrid, fit_geometry, particle_views
    from lffsi_jax.optics import Camera, Lattice, crop, imperx_b6620

    base = imperx_b6620()
    if pitch is None:
        cam = crop(base, n_lenslets[0], n_lenslets[1])
    else:  # views resampled at a finer pitch (the paper's 942×628 views of the 470×313 array)
        cam = Camera(
            base.main_focal,
            base.magnification,
            Lattice("rectangular", *n_lenslets, pitch),
            base.mla_focal,
            base.pixel_pitch,
            base.width_px,
            base.height_px,
            f_number=base.f_number,
        )
    nz, ny, nx = vol_shape
    fov = 0.98 * float(cam.object_pitch) * min(n_lenslets)
    voxel = fov / max(nx, ny) if voxel is None else voxel
    grid = VolumeGrid(
        (-(nx - 1) / 2 * voxel, -(ny - 1) / 2 * voxel, -(nz - 1) / 2 * voxel), voxel, vol_shape
    )
    h = (n_side - 1) // 2
    u = np.arange(-h, h + 1, dtype=np.float32) * (4.0 / h)
    uv = np.stack(np.meshgrid(u, u, indexing="xy"), -1).reshape(-1, 2)
    proj = RayProjector(cam)
    view_shape = (n_lenslets[1], n_lenslets[0])
    geom = fit_geometry(proj, grid, uv, view_shape)
    b = np.asarray(grid.bounds()) * 0.95
    pos = jnp.asarray(
        b[:, 0] + np.random.default_rng(seed).uniform(size=(n_particles, 3)) * (b[:, 1] - b[:, 0]),
        jnp.float32,
    )
    views = particle_views(proj, uv, view_shape, pos)
    jax.block_until_ready(views)
    return cam, grid, geom, views


def time_ours(geom, views, block, iters=(2, 8), repeats=2, kernel="ours"):
    """Seconds per MART iteration (difference of an ``iters[1]`` and an ``iters[0]`` run, so the
    uniform initialisation's projection is excluded; best of ``repeats``) and compile time;
    ``kernel="reference"``: the issue-14 kernel (``mart_reference.py``)."""
    import jax
    from mart_reference import reference_mart

    from lffsi_jax.flow import mart

    def run(n):
        t = time.perf_counter()
        if kernel == "ours":
            jax.block_until_ready(
                mart(geom, views, iterations=n, views_per_block=block, init="uniform").volume
            )
        else:
            jax.block_until_ready(reference_mart(geom, views, n, block))
        return time.perf_counter() - t

    first = run(iters[0])
    best = {n: min(run(n) for _ in range(repeats)) for n in iters}
    return (best[iters[1]] - best[iters[0]]) / (iters[1] - iters[0]), first - best[iters[0]]


def compare_kernels(geom, views, block, iterations) -> float:
    """‖ours − issue-14‖ / ‖issue-14‖ of the volumes after ``iterations`` (uniform start)."""
    import jax.numpy as jnp
    from mart_reference import reference_mart

    from lffsi_jax.flow import mart

    new = mart(geom, views, iterations=iterations, views_per_block=block, init="uniform").volume
    old, _ = reference_mart(geom, views, iterations, block)
    return float(jnp.linalg.norm(new - old) / jnp.linalg.norm(old))


def sparse_blocks(geom, block):
    """Per-block CSR matrices (rows: the block's view pixels; 4 bilinear weights per voxel and
    view at the exact projection, the usual tomographic-PIV weight matrix)."""
    import scipy.sparse as sp

    lin = np.asarray(geom.linear, np.float64)
    qoff = np.asarray(geom.q_offset, np.float64)
    disp = np.asarray(geom.disparity, np.float64)
    nz, ny, nx = geom.vol_shape
    nt, ns = geom.view_shape
    k = disp.shape[0]
    j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    ij = np.stack([i.ravel(), j.ravel()], 1).astype(np.float64)
    order = np.arange(k).reshape(block, k // block).T
    mats = []
    for views_b in order:
        rows, cols, vals = [], [], []
        for r, kk in enumerate(views_b):
            p = np.einsum("zcd,md->zmc", lin, ij) + (qoff + disp[kk])[:, None, :]  # (nz, m, 2)
            p = p.reshape(-1, 2)
            p0 = np.floor(p)
            f = (p - p0).astype(np.float32)
            vox = np.arange(p.shape[0])
            for a, wa in ((0, 1 - f[:, 0]), (1, f[:, 0])):
                for c, wc in ((0, 1 - f[:, 1]), (1, f[:, 1])):
                    s, t = p0[:, 0].astype(np.int64) + a, p0[:, 1].astype(np.int64) + c
                    ok = (s >= 0) & (s < ns) & (t >= 0) & (t < nt)
                    rows.append((r * nt * ns + t * ns + s)[ok].astype(np.int32))
                    cols.append(vox[ok].astype(np.int32))
                    vals.append((wa * wc)[ok])
        m = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(len(views_b) * nt * ns, nz * ny * nx),
            dtype=np.float32,
        )
        m.indices = m.indices.astype(np.int32)
        m.indptr = m.indptr.astype(np.int32)
        mats.append((views_b, m, m.T.tocsr()))
    return mats


def sparse_mart_iteration(mats, e, views, mu, eps):
    b = mats[0][0].shape[0]
    for views_b, a, at in mats:
        img = views[views_b].reshape(-1)
        proj = a @ e
        logr = np.log((img + eps) / (proj + eps))
        e *= np.exp((mu / b) * (at @ logr))
    return e


def rel_diff(a, b) -> float:
    a, b = np.asarray(a, np.float64).reshape(-1), np.asarray(b, np.float64).reshape(-1)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def interleaved_iteration(geom, views, mats, block, eps, repeat=3):
    """One MART iteration (``block`` views per update, from the same start volume), ours and
    SciPy sparse called alternately (``_common.measure_interleaved``: median of ``repeat``
    each, wall and CPU), so a load change on the shared machine hits both alike."""
    import jax.numpy as jnp

    from lffsi_jax.flow import mart

    start = mart(geom, views, iterations=1, views_per_block=block, init="uniform").volume
    e0 = np.asarray(start).reshape(-1)

    def ours(g=geom):
        return mart(g, views, iterations=1, views_per_block=block, init=start).volume

    v = np.asarray(views)
    loop = dataclasses.replace(geom, plan=None)  # the slice loop (the fifth pass's kernel)
    calls = [(ours,), (lambda: sparse_mart_iteration(mats, e0.copy(), v, 0.8, eps),)]
    if geom.plan is not None:
        calls.append((lambda: ours(loop),))
    timed = measure_interleaved(*calls, repeat=repeat)
    (t_ours, a), (t_sparse, b) = timed[:2]
    report(
        f"one MART iteration ({block} views/block), interleaved",
        t_ours,
        t_sparse,
        peer_name="SciPy sparse",
    )
    if geom.plan is not None:
        t_loop, c = timed[2]
        report("  batched path vs slice loop", t_ours, t_loop, peer_name="slice loop")
        print(f"  batched vs slice loop volumes: rel. diff. {rel_diff(a, c):.1e}")
    a = np.asarray(a).reshape(-1)
    rel = rel_diff(a, b)
    # not a correctness check: the sparse weights are one bilinear kernel per voxel and view,
    # ours a bilinear splat onto the footprint grid followed by a bilinear shift
    print(f"(ours vs SciPy sparse after the iteration, different weights: rel. diff. {rel:.1e})")
    jnp.zeros(1)
    return t_ours, t_sparse


def small(args):
    import jax.numpy as jnp

    shape = (32, 64, 64) if args.small else (64, 128, 128)
    n_side, lens = (5, (32, 32)) if args.small else (9, (64, 64))
    block = 5 if args.small else 9
    res = {"machine": machine(), "volume": shape[::-1], "views": n_side**2, "view_shape": lens}
    print(res["machine"])
    print(f"volume {shape[::-1]} voxels (x, y, z), {n_side**2} views of {lens[0]}×{lens[1]}")
    base_rss = rss_mb()
    _, _, geom, views = setup(lens, shape, n_side, n_particles=int(0.05 * lens[0] * lens[1]))
    path = "batched (all slices at once)" if geom.plan is not None else "slice loop"
    print(f"projection path: {path}; plan {geom.plan}")
    res["uniform_start"] = uniform_start(geom, views)
    for b in [block] if args.quick else sorted({1, block, n_side**2}):
        t, c = time_ours(geom, views, b)
        res[f"ours_s_per_iter_block{b}"] = t
        res[f"ours_compile_s_block{b}"] = c
        print(f"ours (matrix-free, {b} views/block): {t:.3f} s/iteration (compile {c:.1f} s)")
    if not args.quick:
        t, c = time_ours(geom, views, block, kernel="reference")
        res[f"reference_s_per_iter_block{block}"] = t
        print(
            f"issue-14 kernel (mart_reference.py, {block} views/block): {t:.3f} s/iteration "
            f"(compile {c:.1f} s); "
            f"ours is {t / res[f'ours_s_per_iter_block{block}']:.2f}× faster"
        )
        res["rel_diff_vs_reference"] = compare_kernels(geom, views, block, 8)
        print(f"8 iterations: ‖ours − issue-14‖/‖issue-14‖ = {res['rel_diff_vs_reference']:.2e}")
    _, bound = traffic_bound(geom, iterations=1, init=False)
    res["bound_s_per_iter"] = bound
    print(
        f"memory-traffic bound {bound:.4f} s/iteration → ours "
        f"{res[f'ours_s_per_iter_block{block}'] / bound:.1f}× "
        "the bound"
    )
    res["ours_peak_rss_mb"] = peak_rss_mb()
    res["ours_rss_increase_mb"] = rss_mb() - base_rss
    ours_state = 4 * (3 * np.prod(shape) + 2 * views.size)  # volume in/out/update + views, ratio
    res["ours_state_mb"] = ours_state / 2**20
    before = rss_mb()
    t = time.perf_counter()
    mats = sparse_blocks(geom, block)
    build = time.perf_counter() - t
    nbytes = sum(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes for _, m, _ in mats)
    nbytes_t = sum(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes for _, _, m in mats)
    res["sparse_weights_mb"] = nbytes / 2**20
    res["sparse_weights_with_transpose_mb"] = (nbytes + nbytes_t) / 2**20
    res["sparse_rss_increase_mb"] = rss_mb() - before
    v = np.asarray(views)
    eps = 1e-6 * float(v.mean())
    t_ours, t_sparse = interleaved_iteration(geom, views, mats, block, eps)
    res["sparse_s_per_iter"] = t_sparse.wall
    res["interleaved"] = {
        "ours_wall_s": t_ours.wall,
        "ours_cpu_s": t_ours.cpu,
        "sparse_wall_s": t_sparse.wall,
        "sparse_cpu_s": t_sparse.cpu,
        "ratio_wall": t_sparse.wall / t_ours.wall,
        "ratio_cpu": t_sparse.cpu / t_ours.cpu,
    }
    print(
        f"scipy sparse ({block} views/block, {sum(m.nnz for _, m, _ in mats) / 1e6:.0f} M "
        f"weights, build "
        f"{build:.1f} s): {res['sparse_s_per_iter']:.3f} s/iteration, weights "
        f"{nbytes / 2**20:.0f} MB "
        f"(+ transpose {nbytes_t / 2**20:.0f} MB)"
    )
    speed = res["interleaved"]["ratio_wall"]  # same-load ratio (the (8 − 2)-iteration time of
    # ours is above, run before the sparse build)
    if not args.quick:
        res["speedup_reference_vs_sparse"] = (
            res["sparse_s_per_iter"] / res[f"reference_s_per_iter_block{block}"]
        )
    mem = nbytes / ours_state
    res["speedup_same_blocks"] = speed
    res["memory_ratio_weights_vs_our_state"] = mem
    print(
        f"ratio at {block} views/block (interleaved): {speed:.2f}× faster wall, "
        f"{res['interleaved']['ratio_cpu']:.2f}× cpu; stored weights / our state (volume "
        f"×3 + views ×2) "
        f"= {mem:.0f}×"
    )
    del mats
    jnp.zeros(1)
    return res


def paper(args):
    import jax
    from mart_reference import reference_mart

    from lffsi_jax.flow import mart

    res = {"machine": machine()}
    lens = (942, 628)
    shape = (args.slab or 240, 400, 400)
    t = time.perf_counter()
    _cam, grid, geom, views = setup(
        lens, shape, 9, n_particles=round(7944 * shape[0] / 240), pitch=0.0385, voxel=0.1
    )
    res["setup_s"] = time.perf_counter() - t
    res["voxel_mm"] = float(grid.voxel)
    res["volume"] = shape[::-1]
    res["footprint"] = geom.q_shape
    print(
        f"{'paper size' if not args.slab else f'paper-size slab of {shape[0]} slices'}: "
        f"{shape[::-1]} voxels of "
        f"{float(grid.voxel):.3f} mm, 81 views of 942×628 (footprint "
        f"{geom.q_shape[1]}×{geom.q_shape[0]}, canvas "
        f"box {geom.canvas_box}); setup {res['setup_s']:.1f} s, RSS {rss_mb():.0f} MB"
    )
    block = 9
    if args.slab:
        res["phases"] = phases(geom, views, block)
        res["uniform_start"] = uniform_start(geom, views)
    kernels = {
        "ours": lambda: (
            mart(geom, views, iterations=1, views_per_block=block, init="uniform").volume
        )
    }
    if args.slab:
        kernels["issue-14 kernel"] = lambda: reference_mart(geom, views, 1, block)[0]
    out = {}
    for name, fn in kernels.items():
        t = time.perf_counter()
        jax.block_until_ready(fn())
        first = time.perf_counter() - t
        t = time.perf_counter()
        out[name] = jax.block_until_ready(fn())
        res[f"{name}_iteration_s"] = time.perf_counter() - t
        res[f"{name}_first_call_s"] = first
        res[f"{name}_peak_rss_mb"] = peak_rss_mb()
        print(
            f"{name}: one MART iteration ({block} views/block, uniform init): "
            f"{res[f'{name}_iteration_s']:.2f} s (first call incl. compile {first:.1f} s); peak "
            f"RSS so far "
            f"{res[f'{name}_peak_rss_mb']:.0f} MB",
            flush=True,
        )
    nbytes, bound = traffic_bound(geom)
    res["bound_s"], res["bound_bytes"] = bound, nbytes
    res["load"] = os.getloadavg()
    print(
        f"memory-traffic bound {nbytes / 1e9:.1f} GB / {nbytes / bound / 1e9:.1f} GB/s = "
        f"{bound:.2f} s → ours "
        f"{res['ours_iteration_s'] / bound:.1f}× the bound; load average "
        + ", ".join(f"{v:.1f}" for v in res["load"])
    )
    if args.slab:
        old = out["issue-14 kernel"]
        res["rel_diff_vs_reference"] = float(
            jax.numpy.linalg.norm(out["ours"] - old) / jax.numpy.linalg.norm(old)
        )
        print(
            f"‖ours − issue-14‖/‖issue-14‖ = {res['rel_diff_vs_reference']:.2e}; issue-14 "
            f"kernel / ours = "
            f"{res['issue-14 kernel_iteration_s'] / res['ours_iteration_s']:.2f}×; "
            f"×{240 / shape[0]:g} slices → "
            f"paper size ≈ {res['ours_iteration_s'] * 240 / shape[0]:.1f} s ours, "
            f"{res['issue-14 kernel_iteration_s'] * 240 / shape[0]:.1f} s issue-14 kernel"
        )
    res["peak_rss_mb"] = peak_rss_mb()
    print(f"peak RSS {res['peak_rss_mb']:.0f} MB (machine total {os_mem_gb():.0f} GB)")
    return res


def phases(geom, views, block: int) -> dict:
    """Seconds of each phase of one block update of ``block`` views, ours and the issue-14
    kernel timed alike, beside the phase's traffic bound (forward 8 B per footprint-pixel
    update, back projection with the fused multiplicative update 4 B)."""
    import jax
    import jax.numpy as jnp
    import mart_reference as ref

    import lffsi_jax.flow._project as project

    order = np.arange(geom.n_views).reshape(block, -1).T
    d, img = geom.disparity[order[0]], jnp.asarray(views)[order[0]]
    e = jnp.full(geom.vol_shape, float(jnp.mean(views)), jnp.float32)
    fn = lambda v, b: v * jnp.exp(0.1 * b)  # noqa: E731
    updates = geom.vol_shape[0] * block * geom.q_shape[0] * geom.q_shape[1]
    bw = bandwidth()
    res = {"bandwidth_gb_s": bw / 1e9}
    for phase, nbytes, ours, old in (
        (
            "forward",
            8,
            lambda v: project.forward_views(geom, e, d),
            lambda v: ref.forward_views(geom, e, d),
        ),
        (
            "back+update",
            4,
            lambda v: project.back_slices(geom, v, d, fn=fn, volume=e),
            lambda v: ref.back_slices(geom, v, d, fn=fn, volume=e),
        ),
    ):
        t_ours, _ = measure(jax.jit(ours), img)
        t_old, _ = measure(jax.jit(old), img)
        report(
            f"{phase} ({block} views, {geom.vol_shape[0]} slices)",
            t_ours,
            t_old,
            peer_name="issue-14 kernel",
            bound_s=nbytes * updates / bw,
        )
        res[phase] = {"ours_s": t_ours.wall, "ours_cpu_s": t_ours.cpu, "issue14_s": t_old.wall}
        res[phase]["bound_s"] = nbytes * updates / bw
    return res


def os_mem_gb():
    import psutil

    return psutil.virtual_memory().total / 2**30


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true", help="quick run (64×64×32 voxels, 25 views)")
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="reference case: only the default block size, no issue-14 kernel",
    )
    ap.add_argument(
        "--paper-only", action="store_true", help="only the paper-size run (in this process)"
    )
    ap.add_argument(
        "--slab",
        type=int,
        default=0,
        help="paper-size views and lateral size, SLAB depth slices only, both kernels "
        "(extrapolate ×240/SLAB)",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.paper_only:
        print(json.dumps(paper(args)))
        return
    res = {"small": small(args)}
    if not args.skip_paper and not args.small:
        extra = ["--slab", str(args.slab)] if args.slab else []
        proc = subprocess.run(
            [sys.executable, __file__, "--paper-only", *extra], capture_output=True, text=True
        )
        print(proc.stdout.strip().rsplit("\n", 1)[0])
        if proc.returncode == 0:
            res["paper"] = json.loads(proc.stdout.strip().splitlines()[-1])
        else:
            print(proc.stderr[-3000:])
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1, default=float)


if __name__ == "__main__":
    main()
