"""The paper's Table 3: POD separation of a moving speckle plate and particles at six densities.

    python benchmarks/table3.py [--small] [--frames 1000] [--lenslets 32 24] \\
        [--rules mendez knee 16]

Scene (Section 5.2 of the paper, ``lffsi_jax.synth`` + ``lffsi_jax.optics``):

* Imperx B6620 camera (Table 1), cropped to ``--lenslets`` microlenses at the middle of the array
  (a window of the full field; the physics of the scene is the paper's, only the sensor is cut).
* Particles uniform in depth z ∈ [−12, 12] mm (the paper's 40×40×24 mm volume; seeded at the same
  number density in a 72 mm cube so nothing that reaches the window starts outside it) at 0, 0.029,
  0.053, 0.077, 0.101, 0.124 particles per microlens, advected by the package's stationary Gaussian
  vortex ring at full size (radius 8 mm, core 2.5 mm, Γ = 20 mm²/frame, axis x). The ring is
  centred at y = −8 mm, so the cropped window looks at its core (the part of the paper's field with
  the ring in it): displacements over the window are 2–6 microlenses/frame (p5–p95). Particles in
  the depth range over the window (± 2 mm) are rendered as 3×3-px Gaussian blobs
  (``kernel="gaussian"``). ``synth.VortexRing`` is not divergence-free (div v = v_ρ/ρ), so the
  density over the window drifts in time; the densities are nested subsets of one set of
  trajectories, sized so that the time-mean density over the window is the table's ppm.
* A speckle plate (dots of 5–9 microlenses, fill 0.6) oscillating sinusoidally between z = 12 and
  18 mm over 10 cycles of the sequence. One render key for every frame, so the surface image is a
  deterministic function of the plate depth (frames at equal depth are rendered once).
* Frames: the noise-free sum, normalised so the sequence maximum is 1 (I_max = 1).

POD: our method of snapshots over the whole sequence. K: each of ``--rules`` (a rule name of
``select_modes`` or a fixed int; ``knee`` is the one to use, see ``separate._select``), plus, as
a reference only, the K that maximises particle q* against the truth ("oracle", searched on 100
frames). Metrics per raw frame, averaged over frames: q* (Eq. 6), SSIM
(scikit-image-equivalent, 7×7 window), PSNR standard 10·log10(1/MSE) and the paper's Eq. 4
10·log10(1/√MSE) (= half the standard one at I_max = 1).

Rendered sequences are cached as .npy under ``--cache`` (default /tmp/lffsi_table3),
never in the repo.
"""

from __future__ import annotations

import argparse
import hashlib
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from lffsi_jax.optics import crop, imperx_b6620, render_particles
from lffsi_jax.separate import pod, psnr, psnr_eq4, q_star, select_modes, separate, ssim
from lffsi_jax.synth import (
    Plate,
    SpeckleTexture,
    VortexRing,
    advect,
    random_particles,
    render_components,
)

DENSITIES = (0.0, 0.029, 0.053, 0.077, 0.101, 0.124)
# paper Table 3: ppm -> (PSNR particle, PSNR background, q* particle, q* background, SSIM p, SSIM b)
PAPER = {
    0.0: (np.inf, np.inf, 1.0, 1.0, 1.0, 1.0),
    0.029: (29.361, 15.463, 0.985, 0.986, 0.979, 0.881),
    0.053: (28.620, 14.545, 0.982, 0.971, 0.977, 0.850),
    0.077: (27.798, 13.868, 0.976, 0.966, 0.976, 0.838),
    0.101: (27.527, 13.053, 0.968, 0.940, 0.972, 0.828),
    0.124: (26.928, 12.417, 0.962, 0.936, 0.965, 0.820),
}
VOLUME = ((-20.0, 20.0), (-20.0, 20.0), (-12.0, 12.0))  # mm, the paper's 40×40×24 mm (rendered)
SEED_BOX = ((-36.0, 36.0), (-36.0, 36.0), (-36.0, 36.0))  # mm, seeded at the same number density
RING = dict(center=(0.0, -8.0, 0.0), axis=(1.0, 0.0, 0.0), radius=8.0, core=2.5, circulation=20.0)
MARGIN = 2.0  # mm around the window in which particles are rendered (their blur reaches ≲ 1 mm)


def _cache_path(cache: Path, tag: str, **params) -> Path:
    h = hashlib.sha1(repr(sorted(params.items())).encode()).hexdigest()[:12]
    return cache / f"{tag}_{h}.npy"


def render_surface_seq(cam, n_frames: int, seed: int, spp: int, cache: Path) -> np.ndarray:
    """Surface frames ``(n, H, W)`` (sensor counts): each distinct plate depth rendered once."""
    path = _cache_path(
        cache, "surface", n=n_frames, lens=(cam.width_px, cam.height_px), seed=seed, spp=spp
    )
    if path.exists():
        return np.load(path)
    ml = float(cam.object_pitch)
    tex = SpeckleTexture(5 * ml, 9 * ml, fill=0.6, background=0.1, seed=seed + 1)
    key = jax.random.key(seed)
    t = (
        np.arange(n_frames) / n_frames
    )  # 10 cycles over the sequence (as ``synth.sinusoidal``, in float64)
    zr = np.round(
        15.0 - 3.0 * np.cos(2 * np.pi * 10.0 * t), 6
    )  # equal depths (to 1 nm) share one render
    uniq, inv = np.unique(zr, return_inverse=True)
    t0 = time.perf_counter()
    imgs = np.stack(
        [
            np.asarray(
                render_components(cam, key, surface=Plate(float(zu), tex), samples_per_pixel=spp)[1]
            )
            for zu in uniq
        ]
    ).astype(np.float32)
    print(
        f"surface: {uniq.size} distinct depths for {n_frames} frames of "
        f"{cam.height_px}×{cam.width_px} px rendered in {time.perf_counter() - t0:.0f} s",
        flush=True,
    )
    out = imgs[inv.ravel()]
    np.save(path, out)
    return out


def render_particle_seqs(cam, n_frames: int, seed: int, cache: Path) -> tuple[dict, dict]:
    """Particle frames ``(n, H, W)`` (sensor counts) per density, and their statistics.

    One set of trajectories serves every density: the densities are nested random subsets of it.
    The ring is not divergence-free (``synth.VortexRing`` is the 2D Lamb–Oseen core swept around
    the ring; div v = v_ρ/ρ), so the density over the window drifts in time (×0.94–1.09 over 500
    frames with the window on the core); the subsets are sized so that the *time-mean* density
    over the window is the table's ppm, and the range is reported."""
    path = _cache_path(
        cache,
        "particles",
        n=n_frames,
        lens=(cam.width_px, cam.height_px),
        seed=seed,
        ring=RING,
        box=SEED_BOX,
        dens=DENSITIES,
    )
    if path.with_suffix(".npz").exists():
        z = np.load(path.with_suffix(".npz"), allow_pickle=True)
        return {d: z[f"d{i}"] for i, d in enumerate(DENSITIES) if d > 0}, z["stats"].item()
    ml = float(cam.object_pitch)
    z0, z1 = VOLUME[2]
    box = np.array(SEED_BOX)
    hx, hy = cam.lattice.n_s * ml / 2 + MARGIN, cam.lattice.n_t * ml / 2 + MARGIN
    window_lenslets = (
        (2 * hx) * (2 * hy) / ml**2
    )  # the rendered window incl. margin, in microlenses
    rho = max(DENSITIES) / (ml**2 * (z1 - z0))  # particles per mm³ at the top density
    n_seed = round(rho * np.prod(box[:, 1] - box[:, 0]))
    key = jax.random.key(seed)
    kp = jax.random.split(key)[0]
    ring = VortexRing(**RING)
    step = jax.jit(lambda q: advect(ring, q))
    pos = random_particles(jax.random.fold_in(key, 7), n_seed, jnp.asarray(box))
    t0 = time.perf_counter()
    traj_idx, traj_pos, disp = [], [], []
    for _ in range(n_frames):  # pass 1: trajectories, and which particles are over the window
        p = np.asarray(pos)
        idx = np.flatnonzero(
            (np.abs(p[:, 0]) < hx) & (np.abs(p[:, 1]) < hy) & (p[:, 2] >= z0) & (p[:, 2] <= z1)
        )
        new = step(pos)
        traj_idx.append(idx)
        traj_pos.append(p[idx].astype(np.float32))
        disp.append(np.linalg.norm(np.asarray(new)[idx] - p[idx], axis=1))
        pos = new
    counts = np.array([i.size for i in traj_idx], np.float64)
    drift = counts.mean() / (max(DENSITIES) * window_lenslets)  # time-mean over nominal
    print(
        f"trajectories of {n_seed} particles in {time.perf_counter() - t0:.0f} s; density over the "
        "window min/mean/max = "
        f"{counts.min() / counts.mean():.2f}/1/{counts.max() / counts.mean():.2f} × its mean (mean "
        f"= {drift:.2f} × the seeded density)",
        flush=True,
    )
    d_all = np.concatenate(disp) / ml
    stats = {
        "drift": drift,
        "range": (counts.min() / counts.mean(), counts.max() / counts.mean()),
        "disp_ml_p5_50_95": tuple(np.percentile(d_all, [5, 50, 95])),
    }
    render = jax.jit(
        lambda p, v: render_particles(cam, p, v, kp, rays_per_particle=64, kernel="gaussian")
    )
    out = {}
    for d in DENSITIES:
        if d == 0:
            continue
        n_d = round(
            n_seed * d / max(DENSITIES) / drift
        )  # the first n_d particles: a uniform subset
        sub = [(ix < n_d) for ix in traj_idx]
        cap = int(max(m.sum() for m in sub)) + 8  # fixed shape: one compile per density
        frames, cnt = [], []
        for m, pp in zip(sub, traj_pos, strict=True):
            sel = np.zeros((cap, 3), np.float32)
            val = np.zeros(cap, np.float32)
            sel[: m.sum()], val[: m.sum()] = pp[m], 20000.0
            frames.append(np.asarray(render(jnp.asarray(sel), jnp.asarray(val))))
            cnt.append(m.sum())
        out[d] = np.stack(frames).astype(np.float32)
        stats[d] = {"n_seed": n_d, "ppm_mean": float(np.mean(cnt)) / window_lenslets}
        print(
            f"  {d:.3f} ppm: {n_d} particles seeded, time-mean {stats[d]['ppm_mean']:.3f} ppm over "
            f"the window ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    np.savez(
        path.with_suffix(".npz"),
        stats=np.array(stats, dtype=object),
        **{f"d{i}": out[d] for i, d in enumerate(DENSITIES) if d > 0},
    )
    return out, stats


def metrics(true_p, est_p, true_s, est_s, chunk: int = 100) -> tuple[float, ...]:
    """(PSNR p, PSNR b, PSNR-Eq.4 p, PSNR-Eq.4 b, q* p, q* b, SSIM p, SSIM b), frame means."""
    acc = []
    for i in range(0, true_p.shape[0], chunk):
        sl = slice(i, i + chunk)
        tp, ep, ts, es = (jnp.asarray(a[sl]) for a in (true_p, est_p, true_s, est_s))
        acc.append(
            np.stack(
                [
                    np.asarray(v, np.float64)
                    for v in (
                        psnr(tp, ep, 1.0),
                        psnr(ts, es, 1.0),
                        psnr_eq4(tp, ep, 1.0),
                        psnr_eq4(ts, es, 1.0),
                        q_star(tp, ep),
                        q_star(ts, es),
                        ssim(tp, ep, 1.0),
                        ssim(ts, es, 1.0),
                    )
                ]
            )
        )
    a = np.concatenate(acc, axis=1)
    return tuple(float(np.nanmean(r)) for r in a)


def oracle_k(
    x: np.ndarray, tp: np.ndarray, u: np.ndarray, k_max: int, n_eval: int = 100
) -> tuple[int, np.ndarray]:
    """The K ∈ [1, k_max] maximising mean particle q* over ``n_eval`` frames (uses the truth)."""
    rows = np.linspace(0, x.shape[0] - 1, min(n_eval, x.shape[0])).astype(int)
    flat = x.reshape(x.shape[0], -1)
    a = u[:, :k_max].T @ flat  # k_max × p: U_kᵀ X, the surface's spatial coefficients
    s = np.zeros((rows.size, flat.shape[1]), np.float32)
    t = tp.reshape(tp.shape[0], -1)[rows]
    tn = np.sqrt(np.sum(t * t, axis=1))
    q = np.empty(k_max)
    for k in range(k_max):
        s += np.outer(u[rows, k], a[k])
        p = np.maximum(flat[rows] - s, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            q[k] = np.nanmean(np.sum(t * p, axis=1) / (tn * np.sqrt(np.sum(p * p, axis=1))))
    return int(np.nanargmax(q) + 1) if np.isfinite(q).any() else 1, q


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--small", action="store_true", help="200 frames, 16×12 lenslets")
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--lenslets", type=int, nargs=2, default=(32, 24))
    ap.add_argument(
        "--rules", nargs="+", default=["knee", "mendez"], help="rule names or fixed K values"
    )
    ap.add_argument(
        "--oracle", action="store_true", help="also report the truth-optimal K (reference)"
    )
    ap.add_argument(
        "--spectrum", action="store_true", help="print the head of σ_i/σ_bulk per density"
    )
    ap.add_argument("--cache", default="/tmp/lffsi_table3")
    ap.add_argument("--out", default=None, help="append the markdown table to this file")
    a = ap.parse_args()
    n, lens = (200, (16, 12)) if a.small else (a.frames, tuple(a.lenslets))
    cache = Path(a.cache)
    cache.mkdir(parents=True, exist_ok=True)
    cam = crop(imperx_b6620(), *lens)
    surf = render_surface_seq(cam, n, 0, 4, cache)
    hdr = (
        "| ppm | rule | K | PSNR p std | PSNR b std | PSNR p Eq.4 | PSNR b Eq.4 (paper p / b) | "
        "q* p (paper) | q* b (paper) | SSIM p (paper) | SSIM b (paper) |"
    )
    all_parts, stats = render_particle_seqs(cam, n, 0, cache)
    rows = []
    print("\n" + hdr, flush=True)
    for d in DENSITIES:
        parts = all_parts[d] if d > 0 else np.zeros_like(surf)
        x = surf + parts
        scale = float(x.max())
        x, ts, tp = (x / scale).astype(np.float32), surf / scale, parts / scale
        res = pod(x, method="snapshots")  # the full spectrum (auto would pick rSVD for n > 350)
        ks = []
        for r in a.rules:
            ks.append((r, int(r) if r.isdigit() else select_modes(res, r)))
        if a.oracle and d > 0:
            ko, _ = oracle_k(x, tp, np.asarray(res.temporal), min(120, n - 1))
            ks.append(("oracle", ko))
        if a.spectrum:
            s = np.asarray(res.sigma, np.float64)
            print(
                "  σ_i/median σ (i = 1..40): "
                f"{np.array2string(s[:40] / np.median(s), precision=1, max_line_width=200)}"
            )
        P = PAPER[d]
        for r, k in ks:
            s_est, p_est = separate(x, res.temporal[:, :k])
            ps, pb, e4p, e4b, qp, qb, sp, sb = metrics(tp, np.asarray(p_est), ts, np.asarray(s_est))
            row = (
                f"| {d:.3f} | {r} | {k} | {ps:.2f} | {pb:.2f} | {e4p:.2f} | {e4b:.2f} ({P[0]:.2f} "
                f"/ {P[1]:.2f}) | {qp:.3f} ({P[2]:.3f}) | {qb:.3f} ({P[3]:.3f}) | {sp:.3f} "
                f"({P[4]:.3f}) | {sb:.3f} ({P[5]:.3f}) |"
            )
            print(row, flush=True)
            rows.append(row)
    info = (
        f"\n{n} frames of {cam.height_px}×{cam.width_px} px ({lens[0]}×{lens[1]} lenslets, Imperx "
        f"B6620 crop), particles in 40×40×24 mm advected by the vortex ring {RING}, plate 12–18 "
        "mm, 10 cycles, noise-free frames normalised to I_max = 1."
    )
    disp = (
        "Particle displacement over the window p5/p50/p95 = "
        f"{'/'.join(f'{v:.1f}' for v in stats['disp_ml_p5_50_95'])} microlenses/frame; "
        f"window density min/max = {stats['range'][0]:.2f}/{stats['range'][1]:.2f} × its "
        "time mean; time-mean ppm: "
        + ", ".join(f"{stats[d]['ppm_mean']:.3f}" for d in DENSITIES if d > 0)
    )
    print(info + "\n" + disp)
    if a.out:
        with open(a.out, "a") as f:
            f.write(
                "\n".join(
                    ["", "### Table 3 reproduction", info, disp, "", hdr, "|" + "---|" * 11, *rows]
                )
                + "\n"
            )


if __name__ == "__main__":
    main()
