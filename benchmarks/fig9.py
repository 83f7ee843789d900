"""The paper's Fig. 9 bench test, synthetic: a speckled plate translated along the optical axis
in 3 mm steps from −15 to +15 mm, Phantom-like hexagonal camera (Table 4: 60 mm lens, M = −0.62,
views resampled ×2 along s), DLFC calibration from rendered dot targets (``lffsi calibrate``);
the plate frames carry a model mismatch the calibration does not know (a vignetting stop
20 mm behind the lens, 0.8 × the aperture) and sensor noise (Poisson + 2 counts read noise).

    python benchmarks/fig9.py [--small]

Prints the fitted slope of measured (median of the valid points) vs set depth (paper 0.99)
and the mean std of the points about their best-fit plane (paper 0.12 mm; depths with ≥ 5
points), plain and ICGN.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine
from fig4 import calibrated_dataset, plate_views


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true", help="crop 48×36 lenslets (minutes on 2 cores)")
    args = ap.parse_args(argv)
    from lffsi_jax.calib import load_calibration, view_grid
    from lffsi_jax.io.camera_file import load_camera
    from lffsi_jax.structure import BundleConfig, bundle_uv, fit_polynomial, reconstruct

    crop = (48, 36) if args.small else (80, 56)
    print(machine())
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        ds = calibrated_dataset(crop, Path(tmp), preset="phantom_veo4k", magnification=-0.62)
        cam, cal = load_camera(ds / "camera.toml"), load_calibration(ds / "cal.npz")
        print(
            f"calibration ({crop[0]}×{crop[1]} hexagonal lenslets): {time.perf_counter() - t0:.0f} "
            f"s, reprojection RMS {float(cal.report['rms']):.4f} lenslets"
        )
    mism = eqx.tree_at(
        lambda c: (c.stop_distance, c.stop_diameter),
        cam,
        (jnp.asarray(20.0), jnp.asarray(0.8 * float(cam.aperture))),
    )
    uv = view_grid(5)
    uv_b = bundle_uv(cal, uv, "gaussian")  # where the Gaussian-sampled views look from
    rng = np.random.default_rng(2)
    depths = np.arange(-15.0, 15.1, 3.0)
    ml = float(cam.object_pitch)
    res = {}
    for m in ("plain", "icgn"):
        cfg = BundleConfig(
            windows=(32, 16, 16),
            overlaps=(16, 8, 8),
            icgn=m == "icgn",
            resample_s=2,
            aspect=float(np.sqrt(3) / 2),
        )
        meas, stds, counts = [], [], []
        for i, z in enumerate(depths):
            vw = plate_views(
                mism, cal.grid, uv, float(z), 0.0, jax.random.key(50 + i), rng, seed=21
            )
            pc = reconstruct(vw, uv_b, cal.dlfc, jax.random.key(i), cfg)
            v = np.asarray(pc.valid)
            p = np.asarray(pc.xyz)[v]
            # a plane through ≤ 3 points has no residual: the std about it needs ≥ 5 points
            if v.sum() >= 5:
                plane, _ = fit_polynomial(jnp.asarray(p, jnp.float32), jnp.ones(len(p)), 1)
                stds.append(
                    float(np.std(p[:, 2] - np.asarray(plane(jnp.asarray(p[:, :2], jnp.float32)))))
                )
            else:
                stds.append(np.nan)
            meas.append(float(np.median(p[:, 2])) if v.sum() >= 1 else np.nan)
            counts.append(int(v.sum()))
            print(
                f"  {m:5s} set {z:+5.1f} mm: measured {meas[-1]:+7.3f} mm, std {stds[-1]:.3f} mm, "
                f"{counts[-1]}/{v.size} points",
                flush=True,
            )
        ok = np.isfinite(meas)
        slope, icpt = np.polyfit(depths[ok], np.asarray(meas)[ok], 1)
        res[m] = (slope, icpt, float(np.nanmean(stds)), counts)
    print(
        f"\nFig. 9 (Phantom-like hexagonal camera M = -0.62, crop {crop[0]}×{crop[1]}, views "
        f"{crop[1]}×{2 * crop[0]}, 81 perspectives; microlens = {ml:.3f} mm)"
    )
    print("method  slope (paper 0.99)  offset mm  mean std mm (paper 0.12)  points per depth")
    for m, (s, c, sd, n) in res.items():
        print(f"{m:6s}  {s:18.4f}  {c:+9.3f}  {sd:10.3f}  {n}")
    return res


if __name__ == "__main__":
    main()
