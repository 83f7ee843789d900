"""Where the surface depth noise sits (issue 13, hexagonal cameras): per-view disparity errors
against the DLFC's disparity of the true plate point, split per window into a part common to
its views (e = a·(u, v), a disparity scale error = a depth error) and the rest.

    python benchmarks/hex_noise.py [--lattice hexagonal|rectangular] [--depths -10,10]
        [--kernel gaussian|bilinear] [--final-passes 1] [--sweep]

Camera, calibration and plates as in ``fig4.py --small`` (56×40 lenslets; hexagonal: 11.5 px per
lenslet), 0° plates. Prints per depth: points, depth-error std (microlenses), the per-view median
|error| (s, t·√3/2 for hex; lenslets), the std over windows of the common part at |uv| = 4.47 px
and the median per-view rest. RESULTS.md, "Hexagonal surface noise (issue 13)".
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine
from fig4 import calibrated_dataset, plate_views


def decompose(err, good, uv):
    """Per window: least-squares a of err ≈ a·uv over its good views; (a's, rest std's)."""
    a_all, rest = [], []
    for e, g in zip(err, good, strict=True):
        g = g & np.all(np.isfinite(e), -1) & (np.abs(e).max(-1) < 0.3)  # gross outliers out
        if g.sum() < 8:
            continue
        x, y = np.concatenate([uv[g, 0], uv[g, 1]]), np.concatenate([e[g, 0], e[g, 1]])
        a = (x @ y) / (x @ x)
        a_all.append(a)
        rest.append(np.std(y - a * x))
    return np.asarray(a_all), np.asarray(rest)


def main(argv=None):
    from lffsi_jax.calib import dlfc_map, load_calibration, view_grid
    from lffsi_jax.io.camera_file import load_camera
    from lffsi_jax.structure import (
        bundle_points,
        measure_disparities,
        split_reference,
        surface_settings,
    )

    ap = argparse.ArgumentParser()
    ap.add_argument("--lattice", choices=("rectangular", "hexagonal"), default="hexagonal")
    ap.add_argument("--depths", default="-10,10", help="plate depths, mm")
    ap.add_argument("--kernel", choices=("gaussian", "bilinear"), default="gaussian")
    ap.add_argument("--final-passes", type=int, default=1)
    ap.add_argument("--sweep", action="store_true", help="first pass from the slope sweep")
    args = ap.parse_args(argv)
    hexagonal = args.lattice == "hexagonal"
    print(machine())
    with tempfile.TemporaryDirectory() as tmp:
        ds = calibrated_dataset(
            (56, 40),
            Path(tmp),
            depths=[float(z) for z in range(-20, 21, 5)],
            preset="phantom_veo4k" if hexagonal else "imperx_b6620",
            magnification=-0.5 if hexagonal else None,
            pixels_per_lenslet=11.5 if hexagonal else None,
        )
        cam, cal = load_camera(ds / "camera.toml"), load_calibration(ds / "cal.npz")
    ml = float(cam.object_pitch)
    radius = float(np.max(np.hypot(*np.asarray(cal.report["views"]).T))) if hexagonal else 5.0
    st = surface_settings(
        cal, uv_radius=radius, view_kernel=args.kernel, min_inliers=8, sweep=args.sweep
    )
    cfg = st.bundle
    uv = view_grid(radius)
    ref, others = split_reference(np.zeros((len(uv), 1, 1)), st.uv)
    b = np.asarray(st.bundle_uv)[others]
    rng = np.random.default_rng(1)
    for i, z0 in enumerate(float(z) for z in args.depths.split(",")):
        views = plate_views(cam, cal.grid, uv, z0, 0.0, jax.random.key(i), rng, kernel=args.kernel)
        dis = measure_disparities(
            views[ref],
            views[others],
            windows=cfg.windows,
            overlaps=cfg.overlaps,
            resample_s=cfg.resample_s,
            snr_exclusion=cfg.snr_exclusion,
            final_passes=args.final_passes,
            uv=jnp.asarray(b) if cfg.sweep else None,
            aspect=cfg.aspect,
        )
        pc = bundle_points(dis, jnp.asarray(b), cal.dlfc, jax.random.key(0), cfg)
        v = np.asarray(pc.valid)
        p = np.asarray(pc.xyz)[v]
        truth = np.stack([p[:, 0], p[:, 1], np.full(len(p), z0)], -1)
        st0 = np.asarray(dlfc_map(cal.dlfc, jnp.asarray(truth)[:, None], jnp.zeros((1, 2))))
        stk = np.asarray(dlfc_map(cal.dlfc, jnp.asarray(truth)[:, None], jnp.asarray(b)[None]))
        scale = np.array([1.0, float(cfg.aspect)])
        err = (np.asarray(dis.disparity)[v] - (stk - st0)) * scale
        good = np.asarray(dis.valid)[v] & (np.asarray(dis.snr)[v] >= float(cfg.snr_threshold))
        med = np.nanmedian(np.abs(err[good]), 0)
        a, rest = decompose(err, good, b)
        print(
            f"{args.lattice} z0 {z0:+.0f} mm: {v.sum()} points, depth std "
            f"{np.std(p[:, 2] - z0) / ml:.3f} microlenses; per-view median |error| "
            f"{med[0]:.4f} / {med[1]:.4f} lenslets; common part at |uv| 4.47 px: std "
            f"{4.47 * np.std(a):.4f}, rest {np.median(rest):.4f} lenslets",
            flush=True,
        )


if __name__ == "__main__":
    main()
