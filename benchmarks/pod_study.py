"""POD separation against the noise floor, on sequences made with ``lffsi synth`` options that the
default data set does not use.

    python benchmarks/pod_study.py [--frames 60] [--densities 0.02 0.053 0.065] [--out RESULTS.md]

Scene (``synth.write_dataset``): Imperx B6620 cropped to 32×24 lenslets (450×337 px); a speckle
plate oscillating in depth between z = 12 and 18 mm (6.7 Hz at 100 frames/s: 4 periods in 60
frames, so its defocus and disparity change); particles in a 5.2×4×13 mm volume swept by the
vortex ring of benchmarks/table3.py (radius 8 mm, core 2.5 mm, Γ = 20 mm²/frame, centred at
y = −8 mm: the window looks at its core; particles that leave the box are replaced by ones
entering where the flow comes in, ``particles.boundary = "inflow"``, so the seeding stays uniform
over 1000 frames), 100 000 counts per particle (256 rays, Gaussian
kernel), ``--static`` of them held still (``particles.static_fraction``); read noise 17 counts
(0.5 % of the frame maximum) plus shot noise (4 electrons per count). Rendered data are cached
under ``--cache`` (never in the repo).

Rows per density (frames minus the black level; scores per frame, averaged; SSIM with the
sequence's noise-free maximum as the data range, 7×7 window):

* plain POD, K by ``knee`` (what ``lffsi separate --algorithm pod`` does), and at the K ∈ 1…8
  that maximises particle q* against the truth (a reference only: it needs the truth);
* robust (``lffsi separate`` default), K by ``knee``, and at the plain-POD oracle K;
* the noise floor: the true particles (surface) plus the frames' own sensor noise, scored
  against the true particles (surface);
* the paper's Table 3 at 0.053 ppm (particle q* 0.982, SSIM 0.977; surface SSIM 0.850).
"""

from __future__ import annotations

import argparse
import glob
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import tifffile
from _common import machine

from lffsi_jax.separate import SeparateSettings, q_star, separate_stack, ssim
from lffsi_jax.synth import SynthConfig, write_dataset

PAPER = {0.053: (0.982, 0.977, 0.850)}  # Table 3: particle q*, particle SSIM, background SSIM


def config(ppm: float, n: int, static: float) -> SynthConfig:
    return SynthConfig(
        camera={"crop": (32, 24)},
        sequence={"n_frames": n, "seed": 3},
        particles={
            "density_ppm": ppm,
            "volume_mm": ((-2.6, 2.6), (-2.0, 2.0), (-6.5, 6.5)),
            "rays": 256,
            "counts": 100000.0,
            "kernel": "gaussian",
            "static_fraction": static,
        },
        flow={
            "center_mm": (0.0, -8.0, 0.0),
            "radius_mm": 8.0,
            "core_mm": 2.5,
            "circulation_mm2": 20.0,
        },
        surface={"frequency_hz": 100.0 / 15, "counts": 1500.0},
        target={"enabled": False},
        sensor={"read_noise_counts": 17.0, "electrons_per_count": 4.0},
    )


def load(folder: Path):
    def stack(pattern):
        return np.stack(
            [tifffile.imread(f) for f in sorted(glob.glob(str(folder / pattern)))]
        ).astype(np.float32)

    return (
        stack("frames/*.tif") - 10.0,
        stack("truth/particles/*.tif"),
        stack("truth/surface/*.tif"),
    )


def scores(p, s, p_est, s_est, data_range):
    j = jnp.asarray
    return (
        float(jnp.mean(q_star(j(p), j(p_est)))),
        float(jnp.mean(ssim(j(p), j(p_est), data_range))),
        float(jnp.mean(ssim(j(s), j(s_est), data_range))),
    )


def oracle_k(x, p, k_max=8):
    """The K maximising mean particle q* of plain POD (dense, against the truth)."""
    flat = x.reshape(x.shape[0], -1).astype(np.float64)
    u = np.linalg.eigh(flat @ flat.T)[1][:, ::-1]
    pt = p.reshape(p.shape[0], -1)
    q = []
    for k in range(1, k_max + 1):
        est = np.maximum(flat - u[:, :k] @ (u[:, :k].T @ flat), 0)
        q.append(np.mean(np.sum(pt * est, 1) / np.sqrt(np.sum(pt**2, 1) * np.sum(est**2, 1))))
    return int(np.argmax(q) + 1)


def study(ppm, n, static, cache: Path) -> list[str]:
    folder = cache / f"ppm{ppm:g}_n{n}_static{static:g}"
    if not (folder / "truth" / "truth.nc").exists():
        t0 = time.perf_counter()
        write_dataset(config(ppm, n, static), folder, progress=False)
        print(f"rendered {folder.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    x, p, s = load(folder)
    rng = float((p + s).max())
    noise = x - p - s
    # the particles' per-pixel temporal mean (RMS over pixels) against their RMS: small when
    # particles cross each pixel briefly, 1 for particles that never move
    ratio = float(np.sqrt(np.mean(p.mean(0) ** 2) / np.mean(p**2)))
    ko = oracle_k(x, p)
    rows = [("noise floor", "–", scores(p, s, p + noise, s + noise, rng), 0.0)]
    for name, st in (
        ("plain POD, knee", SeparateSettings(algorithm="pod", out_dtype="float32")),
        ("plain POD, oracle K", SeparateSettings(algorithm="pod", modes=ko, out_dtype="float32")),
        ("robust, knee", SeparateSettings(out_dtype="float32")),
        ("robust, oracle K of plain POD", SeparateSettings(modes=ko, out_dtype="float32")),
    ):
        r = separate_stack(x, st, progress=False)
        rows.append((name, str(r.k), scores(p, s, r.particles, r.surface, rng), r.seconds))
    if ppm in PAPER:
        rows.append(("paper Table 3", "–", PAPER[ppm], float("nan")))
    head = (
        f"\n{ppm:g} ppm, {n} frames of {x.shape[1]}×{x.shape[2]} px, static fraction {static:g} "
        f"(particle temporal mean / RMS = {ratio:.2f} per pixel), "
        f"noise σ / max = {noise.std() / rng:.4f}"
    )
    lines = [
        head,
        "",
        "| method | K | particle q* | particle SSIM | surface SSIM | s |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, k, (q, sp, ss), sec in rows:
        lines.append(
            f"| {name} | {k} | {q:.4f} | {sp:.4f} | {ss:.4f} | "
            f"{'' if sec != sec else f'{sec:.1f}'} |"
        )
    print("\n".join(lines), flush=True)
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--densities", type=float, nargs="+", default=[0.02, 0.053, 0.065])
    ap.add_argument("--static", type=float, default=0.0, help="particles.static_fraction")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/lffsi_pod_study"))
    ap.add_argument("--out", default=None, help="append the markdown tables to this file")
    a = ap.parse_args()
    md = [f"machine: {machine()}"]
    for d in a.densities:
        md += study(d, a.frames, a.static, a.cache)
    if a.out:
        with open(a.out, "a") as f:
            f.write("\n".join(md) + "\n")


if __name__ == "__main__":
    main()
