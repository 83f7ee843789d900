"""Time to reconstruct one Table-1 frame end to end: raw 6600×4400 → 81 perspective views of
470×313 (decode) → disparity bundling (multigrid correlation of 80 view pairs, final pass,
optional IC-GN, RANSAC, inverse-DLFC triangulation) → smoothness-regularised surface fit.

    python benchmarks/surface_frame.py [--small]

The views' content is a speckle image shifted by the thin-lens disparity of a plate at
z = 10 mm (Fourier shift), so the timing reflects real correlation work; the DLFC is fitted to
``optics.project`` correspondences (timing only). The decode is timed on a raw frame of the
same size. No peer runs this chain; the paper gives no timing (its workflow: MATLAB, 81 views of
942×628).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, measure


def _speckle_views(cam, uv, z, rng):
    from scipy import ndimage

    n_t, n_s = cam.lattice.n_t, cam.lattice.n_s
    yy, xx = np.mgrid[:n_t, :n_s]
    img = np.zeros((n_t, n_s))
    for _ in range(int(n_t * n_s / 80)):
        cy, cx, r = rng.uniform(0, n_t), rng.uniform(0, n_s), rng.uniform(2.5, 4.5)
        sl = (slice(max(0, int(cy) - 6), int(cy) + 7), slice(max(0, int(cx) - 6), int(cx) + 7))
        img[sl] = np.maximum(
            img[sl], 1 / (1 + np.exp((np.hypot(yy[sl] - cy, xx[sl] - cx) - r) / 0.5))
        )
    d = np.asarray(cam.disparity(z, jnp.asarray(uv, jnp.float32)))  # (k, 2) (Δs, Δt)
    f = np.fft.fft2(img)
    return np.stack(
        [np.real(np.fft.ifft2(ndimage.fourier_shift(f, (dt, ds)))) for ds, dt in d]
    ).astype(np.float32)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--small", action="store_true", help="a 160×120-lenslet crop instead of the full 470×313"
    )
    ap.add_argument("--icgn", action="store_true", help="also time the IC-GN option")
    args = ap.parse_args(argv)
    from lffsi_jax import lightfield as lf
    from lffsi_jax import optics
    from lffsi_jax.calib import default_z_order, fit_dlfc, view_grid
    from lffsi_jax.structure import BundleConfig, fit_smooth_surface, reconstruct

    print(machine())
    cam = optics.imperx_b6620()
    if args.small:
        cam = optics.crop(cam, 160, 120)
    uv = view_grid(5)
    rng = np.random.default_rng(0)
    views = jnp.asarray(_speckle_views(cam, uv, 10.0, rng))
    # DLFC from the exact model (timing only)
    g = np.linspace(-0.45, 0.45, 7)
    w, h = cam.lattice.n_s * float(cam.object_pitch), cam.lattice.n_t * float(cam.object_pitch)
    pts = np.array([(x * w, y * h, z) for z in np.linspace(-20, 20, 9) for x in g for y in g])
    xyz, uvv = np.repeat(pts, len(uv), 0), np.tile(uv, (len(pts), 1))
    st = np.asarray(
        jax.vmap(optics.project, (None, 0, 0))(
            cam, jnp.asarray(xyz, jnp.float32), jnp.asarray(uvv, jnp.float32)
        )
    )
    dlfc = fit_dlfc(xyz, uvv, st, order=3, z_order=default_z_order(3, 9))[
        0
    ]  # depth terms: 9 depths

    with jax.numpy_rank_promotion("allow"):
        centres = cam.microimage_centers()
    grid = lf.LensletGrid(
        "rectangular",
        (cam.height_px, cam.width_px),
        centres[0, 0],
        np.diag([float(cam.pixels_per_lenslet)] * 2),
        centres,
    )
    raw = jnp.asarray(rng.uniform(0, 4095, (cam.height_px, cam.width_px)).astype(np.float32))
    uv_j = jnp.asarray(uv, jnp.float32)

    def timed(fn, repeat=2):
        """(compile s, median warm s, result) through the one timing helper."""
        t, out = measure(fn, repeat=repeat)
        return t.first - t.wall, t.wall, out

    c_dec, t_dec, _ = timed(lambda: lf.perspective_views(raw, grid, uv_j)[0])
    print(
        f"sizes: raw {cam.width_px}×{cam.height_px}, {len(uv)} views of "
        f"{cam.lattice.n_s}×{cam.lattice.n_t}, windows 32/16/16 overlaps 16/8/8"
    )
    print(f"decode raw → 81 views:         {t_dec:8.2f} s   (compile {c_dec:.1f} s)")
    total = {"plain": t_dec}
    for name in ["plain"] + (["icgn"] if args.icgn else []):
        cfg = BundleConfig(
            windows=(32, 16, 16), overlaps=(16, 8, 8), icgn=name == "icgn", batch_size=8
        )
        c, t, pc = timed(
            lambda cfg=cfg: reconstruct(views, uv, dlfc, jax.random.key(0), cfg), repeat=1
        )
        v = np.asarray(pc.valid)
        err = np.asarray(pc.xyz)[v, 2] - 10.0
        print(
            f"bundling ({name:5s}):              {t:8.2f} s   (compile {c:.1f} "
            f"s); {v.sum()}/{v.size} valid points, z error mean "
            f"{err.mean():+.3f} mm std {err.std():.3f} mm"
        )
        xyz = jnp.where(pc.valid[:, None], pc.xyz, jnp.nan)
        cs, ts, _ = timed(
            lambda xyz=xyz, pc=pc: fit_smooth_surface(
                xyz, jnp.where(pc.valid, pc.confidence + 1e-3, 0.0), (32, 32), jnp.asarray(1.0)
            ),
            repeat=1,
        )
        print(f"surface fit 32×32 ({name:5s}):     {ts:8.2f} s   (compile {cs:.1f} s)")
        total[name] = t_dec + t + ts
        print(f"end to end ({name:5s}):            {total[name]:8.2f} s per frame")


if __name__ == "__main__":
    main()
