"""Where the surface depth noise sits (issue 13, hexagonal cameras): per-view disparity errors
against the DLFC's disparity of the true plate point, split per window into a part common to
its views (e = a·(u, v), a disparity scale error = a depth error) and the rest.

    python benchmarks/hex_noise.py [--lattice hexagonal|rectangular] [--depths=-10,10]
        [--kernel gaussian|bilinear] [--final-passes 1] [--sweep] [--predictor field|affine]
    python benchmarks/hex_noise.py --bundle-check DIR [--depths=-20,-10,10,20]

Camera, calibration and plates as in ``fig4.py --small`` (56×40 lenslets; hexagonal: 11.5 px per
lenslet), 0° plates. Prints per depth: points, depth-error std (microlenses), the per-view median
|error| (s, t·√3/2 for hex; lenslets), the std over windows of the common part at |uv| = 4.47 px
and the median per-view rest. RESULTS.md, "Hexagonal surface noise (issue 13)".

``--bundle-check DIR`` (a ``fig4.py --keep DIR`` folder): no correlation. The camera's own
disparities (``optics.project`` of 0° plate points at the final windows, looking from the
Gaussian views' footprint centroids, ``footprint_uv``) mapped into the calibrated grid's
coordinates, bundled and triangulated through the *calibrated* DLFC at ``bundle_uv`` (as
``surface`` does); and, for the DLFC alone, the disparities seen from the nominal (u, v)
triangulated there: the depth bias and std that the calibration and the bundling leave
(RESULTS.md, "Hexagonal surfaces, fourth pass").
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


def _lattice_grid(cam):
    """(origin, basis) of the lattice-model lenslet grid of ``cam`` (continuous (s, t) → px)."""
    c = np.asarray(cam.microimage_centers(), np.float64)
    e_s = c[0, 1] - c[0, 0]
    hexagonal = cam.lattice.kind == "hexagonal"
    e_t = c[1, 0] - c[0, 0] - (0.5 * e_s if hexagonal else 0.0)
    return c[0, 0] + (0.25 * e_s if hexagonal else 0.0), np.stack([e_s, e_t])


def bundle_check(folder: Path, depths):
    """Depth bias / std (microlenses) of exact disparities through the calibrated chain."""
    from lffsi_jax.calib import load_calibration, view_grid
    from lffsi_jax.correlate import window_grid
    from lffsi_jax.io.camera_file import load_camera
    from lffsi_jax.lightfield import footprint_uv
    from lffsi_jax.optics import project
    from lffsi_jax.structure import bundle_points, split_reference, surface_settings
    from lffsi_jax.structure._disparity import Disparities

    cam, cal = load_camera(folder / "camera.toml"), load_calibration(folder / "cal.npz")
    ml, g = float(cam.object_pitch), cal.grid
    exact = _lattice_grid(cam)
    calib = (np.asarray(g.origin, np.float64), np.asarray(g.basis, np.float64))
    to_px = lambda o, st: o[0] + st @ o[1]  # noqa: E731
    from_px = lambda o, px: np.linalg.solve(o[1].T, (px - o[0]).T).T  # noqa: E731
    radius = cal.uv_radius
    st = surface_settings(cal, uv_radius=radius, view_kernel="gaussian", min_inliers=8)
    cfg = st.bundle
    uv = view_grid(radius)
    _, others = split_reference(np.zeros((len(uv), 1, 1)), st.uv)
    nominal = np.asarray(uv, np.float32)[others]
    seen = np.asarray(footprint_uv(jnp.asarray(nominal), "gaussian", cal.aperture_radius_px, g))
    grid = window_grid((g.n_t, cfg.resample_s * g.n_s), cfg.windows[-1], cfg.overlaps[-1])
    rc = np.asarray(grid.positions(), np.float64).reshape(-1, 2)
    st_ex = from_px(exact, to_px(calib, np.stack([rc[:, 1] / cfg.resample_s, rc[:, 0]], -1)))
    views = jax.vmap(jax.vmap(lambda p, w: project(cam, p, w), (None, 0)), (0, None))
    print(f"{folder}: aperture radius {cal.aperture_radius_px:.3f} px, RMS {cal.report['rms']:.4f}")
    for z0 in depths:
        basis_pts = [jnp.asarray([x, y, z0], jnp.float32) for x, y in ((0, 0), (1, 0), (0, 1))]
        base = np.stack([np.asarray(project(cam, q, jnp.zeros(2))) for q in basis_pts])
        xy = np.linalg.solve(
            np.stack([base[1] - base[0], base[2] - base[0]], 1), (st_ex - base[0]).T
        )
        pts = jnp.asarray(np.c_[xy.T, np.full(len(st_ex), z0)], jnp.float32)
        st0 = from_px(calib, to_px(exact, np.asarray(views(pts, jnp.zeros((1, 2))))[:, 0]))
        bundled = np.asarray(st.bundle_uv)[others]
        for label, looks, b in (("nominal", nominal, nominal), ("bundle_uv", seen, bundled)):
            stk = np.asarray(views(pts, jnp.asarray(looks)))
            d = from_px(calib, to_px(exact, stk.reshape(-1, 2))).reshape(stk.shape) - st0[:, None]
            n, k = d.shape[:2]
            dis = Disparities(
                jnp.asarray(st0, jnp.float32),
                jnp.asarray(d, jnp.float32),
                jnp.full((n, k), jnp.inf),
                jnp.ones((n, k)),
                jnp.ones((n, k), bool),
                jnp.ones(n),
                grid.counts,
            )
            pc = bundle_points(dis, jnp.asarray(b), cal.dlfc, jax.random.key(0), cfg)
            e = (np.asarray(pc.xyz)[np.asarray(pc.valid), 2] - z0) / ml
            print(
                f"z0 {z0:+.0f} mm, {label:9s}: {e.size} points, bias {np.mean(e):+.3f}, "
                f"std {np.std(e):.3f} microlenses",
                flush=True,
            )


def main(argv=None):
    from lffsi_jax.calib import dlfc_map, load_calibration, view_grid
    from lffsi_jax.io.camera_file import load_camera
    from lffsi_jax.structure import (
        bundle_points,
        measure_disparities,
        split_reference,
        surface_settings,
    )
    from lffsi_jax.structure._bundle import final_predictor

    ap = argparse.ArgumentParser()
    ap.add_argument("--lattice", choices=("rectangular", "hexagonal"), default="hexagonal")
    ap.add_argument("--depths", default="-10,10", help="plate depths, mm")
    ap.add_argument("--kernel", choices=("gaussian", "bilinear"), default="gaussian")
    ap.add_argument("--final-passes", type=int, default=1)
    ap.add_argument("--sweep", action="store_true", help="first pass from the slope sweep")
    ap.add_argument(
        "--predictor",
        choices=("field", "affine"),
        default=None,
        help="final pass (BundleConfig.final_predictor; default: the lattice's)",
    )
    ap.add_argument(
        "--bundle-check", default=None, metavar="DIR", help="a fig4.py --keep folder (see doc)"
    )
    args = ap.parse_args(argv)
    if args.bundle_check is not None:
        print(machine())
        return bundle_check(Path(args.bundle_check), [float(z) for z in args.depths.split(",")])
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
    radius = cal.uv_radius if hexagonal else 5.0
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
            predictor=args.predictor or final_predictor(cfg),
            box=cfg.view_box,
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
