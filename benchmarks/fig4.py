"""The paper's Fig. 4 study with our renderer: speckle plate (dots 5–9 microlenses) at depths
−20 … +20 mm and tilts 0°, 15°, 30°, 45°, Table 1 camera (cropped), 81 perspectives
(|uv| ≤ 5 px), windows [32, 16, 16] / overlaps [16, 8, 8] on native views (= the paper's
[64, 32, 32] / [32, 16, 16] on 2× resampled 942×628 views; hexagonal: w rows × 2w columns on
the half-pitch views, ``surface_settings``), SNR 4, RANSAC 0.2 microlens.
The DLFC calibration is fitted by ``lffsi calibrate`` from rendered dot-target images at
−20 … 20 mm every 5 mm (16 spp, sensor noise); the plates are rendered with 32 spp, other keys,
Poisson noise (2000 counts peak) and read noise.

    python benchmarks/fig4.py [--small] [--lattice hexagonal --pixels-per-lenslet 11.5]
        [--methods plain] [--kernel gaussian|bilinear] [--sweep] [--keep DIR] [--tilts 15,45]
        [--seed 2]

``--lattice hexagonal``: the Phantom-like camera (60 mm, M −0.5, hexagonal lenslets; with
``--pixels-per-lenslet`` that many px per microimage), views at half pitch along s, t in rows
(``surface_settings``). The perspectives are the surface stage's default
(``structure.default_uv_radius``: with 11.5 px per lenslet the 49 views |uv| ≤ 4 px of the
calibration's 69). The default crop (96×64) is the one to quote on the hexagonal camera:
``--small``'s 40 lenslet rows hold the ±20 mm plates' 6–7 rows of disparity poorly in its
32-row first-pass windows (RESULTS.md, "Symmetric view footprints"). ``--sweep``: the first
pass starts from the slope sweep over all views (``BundleConfig.sweep``). ``--keep DIR``: write
the data set and calibration (``camera.toml``, ``cal.npz``, ...) and every plate's views
(``views/t{tilt}_z{z0}.npy``, with ``views/uv.npy``) into DIR and keep them (default: a deleted
temporary folder). ``--seed N``: another draw of the plates' noise and rays. Also prints the
depth-scale error: the slope of the depth error against the true depth over the plates with
|z0| ≤ 15 mm.

Prints the std of the depth error (microlenses = 0.154 mm) per tilt beside the paper's
0.123 / 0.238 / 0.270 / 0.347 (over all points of all depths, bias included, and the mean of the
per-depth stds), the bias near the focal plane (|z0| ≤ 5 mm), for plain / ICGN /
ICGN + smoothness-regularised fit (error of the fitted surface at the valid points).
Methods ending in ``-field`` / ``-affine`` set the final pass's predictor
(``BundleConfig.final_predictor``; default: ``affine`` on every lattice, on rectangular
cameras since RESULTS.md "Rect 0° plates"), e.g. ``--methods plain,plain-field`` compares both
on the same plates; ``-nobox`` correlates the whole views, also the pixels off the sensor
(``BundleConfig.view_box``, what ``surface`` did before it; RESULTS.md, "Hexagonal 0° plates").
``-measured`` / ``-model``: where the Gaussian views look from, the calibration's dots or the
footprint model (``surface_settings(view_positions=)``; default: measured on rectangular
cameras, the model on hexagonal ones). ``--white``: the plate views flat-fielded by the data set's
white, as ``lffsi surface --white`` and ``lffsi run`` decode them (and as the calibration decodes
its target). ``--calibration-kernel gaussian``: the target decoded with the surface's kernel (no
view correction needed). ``--tilts``: a subset (the plates' noise draws then differ from the full
run's).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine

PAPER = {0.0: 0.123, 15.0: 0.238, 30.0: 0.270, 45.0: 0.347}


def calibrated_dataset(
    crop,
    out: Path,
    *,
    preset="imperx_b6620",
    magnification=None,
    stop=None,
    depths=(-20.0, -10.0, 0.0, 10.0, 20.0),
    order=3,
    pixels_per_lenslet=None,
    view_kernel="bilinear",
):
    """A synthetic data set (white, dark, dot targets at −20 … 20 mm) and its calibration
    (target views decoded with ``view_kernel``)."""
    from lffsi_jax.cli.main import main
    from lffsi_jax.synth._config import SynthConfig
    from lffsi_jax.synth._dataset import write_dataset

    cam = {"crop": list(crop), "preset": preset}
    if magnification is not None:
        cam["magnification"] = magnification
    if pixels_per_lenslet is not None:
        cam["pixels_per_lenslet"] = pixels_per_lenslet
    sensor = (
        {}
        if stop is None
        else {"vignetting_stop_distance_mm": stop[0], "vignetting_stop_diameter_mm": stop[1]}
    )
    cfg = SynthConfig.model_validate(
        {
            "camera": cam,
            "sequence": {"n_frames": 1},
            "particles": None,
            "flow": {"kind": "none"},
            "surface": {"kind": "none"},
            "target": {"depths_mm": list(depths), "samples_per_pixel": 16},
            "output": {"components": False},
            "sensor": sensor,
        }
    )
    with jax.numpy_rank_promotion("allow"):
        write_dataset(cfg, out, progress=False)
    assert (
        main(
            [
                "calibrate",
                "--white",
                str(out / "white.tif"),
                "--dark",
                str(out / "dark.tif"),
                "--target",
                str(out / "target.toml"),
                "--camera",
                str(out / "camera.toml"),
                "--out",
                str(out / "cal.npz"),
                "--order",
                str(order),
                "--view-kernel",
                view_kernel,
            ]
        )
        == 0
    )
    return out


def plate_views(
    cam,
    grid,
    uv,
    z0,
    tilt,
    key,
    rng,
    *,
    spp=32,
    seed=11,
    counts=2000.0,
    kernel="gaussian",
    white=None,
):
    from lffsi_jax.lightfield import perspective_views
    from lffsi_jax.optics import render_surface
    from lffsi_jax.synth import Plate, SpeckleTexture

    ml = float(cam.object_pitch)
    tex = SpeckleTexture(5 * ml, 9 * ml, fill=0.6, seed=seed)
    with jax.numpy_rank_promotion("allow"):
        img = counts * render_surface(
            cam, Plate(z0, tex, tilt_deg=tilt), key, samples_per_pixel=spp
        )
    raw = rng.poisson(np.asarray(img)).astype(np.float32) + rng.normal(0, 2.0, img.shape).astype(
        np.float32
    )
    return perspective_views(raw, grid, uv, kernel=kernel, white=white)[0]


def errors(
    cal,
    views,
    uv,
    z0,
    tilt,
    method,
    key,
    windows,
    overlaps,
    lam=10.0,
    kernel="gaussian",
    sweep=False,
):
    """Depth errors (mm) at the valid points, and the point count, for one method (settings of
    ``surface_settings``: for a hexagonal camera half-pitch views; views placed by ``kernel``)."""
    from lffsi_jax.structure import fit_smooth_surface, reconstruct, surface_settings

    st = surface_settings(
        cal,
        uv_radius=float(np.max(np.hypot(uv[:, 0], uv[:, 1]))),
        view_kernel=kernel,
        windows=windows,
        overlaps=overlaps,
        icgn=method.startswith("icgn"),
        icgn_shape="translation" if "icgn-t" in method else "affine",
        min_inliers=8,
        snr_exclusion=4,
        sweep=sweep,
        final_predictor=next((p for p in ("field", "affine") if method.endswith("-" + p)), None),
        view_positions=next((p for p in ("measured", "model") if method.endswith("-" + p)), None),
        view_box=((0, views.shape[1]), (0, views.shape[2])) if method.endswith("-nobox") else None,
    )
    pc = reconstruct(views, st.bundle_uv, cal.dlfc, key, st.bundle)
    v = np.asarray(pc.valid)
    p = np.asarray(pc.xyz)[v]
    truth = z0 + p[:, 0] * np.tan(np.deg2rad(tilt))
    if method.endswith("+smooth") and v.sum() >= 3:
        xyz = jnp.where(pc.valid[:, None], pc.xyz, jnp.nan)
        hg = fit_smooth_surface(
            xyz, jnp.where(pc.valid, pc.confidence + 1e-3, 0.0), (12, 12), jnp.asarray(lam)
        )
        z = np.asarray(hg(jnp.asarray(p[:, :2])))
        return z - truth, int(v.sum()), truth
    return p[:, 2] - truth, int(v.sum()), truth


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--small", action="store_true", help="crop 56×40 lenslets, 5 depths (minutes on 2 cores)"
    )
    ap.add_argument("--order", type=int, choices=(3, 4), default=3, help="DLFC order (default 3)")
    ap.add_argument("--lattice", choices=("rectangular", "hexagonal"), default="rectangular")
    ap.add_argument("--pixels-per-lenslet", type=float, default=None, help="microimage pitch, px")
    ap.add_argument("--methods", default="plain,plain+smooth,icgn,icgn+smooth")
    ap.add_argument(
        "--kernel", choices=("gaussian", "bilinear"), default="gaussian", help="view kernel"
    )
    ap.add_argument(
        "--sweep", action="store_true", help="first pass from the slope sweep (BundleConfig.sweep)"
    )
    ap.add_argument(
        "--keep", default=None, metavar="DIR", help="keep data set, calibration and views in DIR"
    )
    ap.add_argument("--tilts", default="0,15,30,45", help="plate tilts, degrees")
    ap.add_argument(
        "--seed",
        type=int,
        default=1,
        help="the plates' noise and ray draw (1: the runs in RESULTS.md; the speckle stays)",
    )
    ap.add_argument(
        "--white",
        action="store_true",
        help="flat-field the plate views with the data set's white (as lffsi surface --white)",
    )
    ap.add_argument(
        "--calibration-kernel",
        choices=("bilinear", "gaussian"),
        default="bilinear",
        help="lffsi calibrate --view-kernel (default bilinear, its default)",
    )
    args = ap.parse_args(argv)
    from lffsi_jax.calib import load_calibration
    from lffsi_jax.io.camera_file import load_camera

    crop = (56, 40) if args.small else (96, 64)
    depths = (
        [-20.0, -10.0, -5.0, 0.0, 5.0, 10.0, 20.0]
        if args.small
        else [float(z) for z in range(-20, 21, 5)]
    )
    tilts = [float(t) for t in args.tilts.split(",")]
    methods = args.methods.split(",")
    hexagonal = args.lattice == "hexagonal"
    windows, overlaps = None, None  # surface_settings: [32, 16, 16] rect, w × 2w hex
    print(machine())
    keep = None if args.keep is None else Path(args.keep)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        if keep is not None:
            keep.mkdir(parents=True, exist_ok=True)
        ds = calibrated_dataset(
            crop,
            Path(tmp) if keep is None else keep,
            depths=[float(z) for z in range(-20, 21, 5)],
            order=args.order,
            preset="phantom_veo4k" if hexagonal else "imperx_b6620",
            magnification=-0.5 if hexagonal else None,
            pixels_per_lenslet=args.pixels_per_lenslet,
            view_kernel=args.calibration_kernel,
        )
        cam, cal = load_camera(ds / "camera.toml"), load_calibration(ds / "cal.npz")
        white = None
        if args.white:
            from lffsi_jax.io.tiff import read_tiff

            white = read_tiff(ds / "white.tif").astype(np.float32) - read_tiff(ds / "dark.tif")
        print(
            f"calibration ({crop[0]}×{crop[1]} lenslets): {time.perf_counter() - t0:.0f} s, "
            f"reprojection RMS {float(cal.report['rms']):.4f} lenslets"
        )
    ml = float(cam.object_pitch)
    from lffsi_jax.structure import surface_settings

    uv = surface_settings(cal, view_kernel=args.kernel).uv  # the surface stage's own views
    if keep is not None:
        (keep / "views").mkdir(exist_ok=True)
        np.save(keep / "views" / "uv.npy", np.asarray(uv))
    rng = np.random.default_rng(args.seed)
    rows = []
    for tilt in tilts:
        errs = {m: [] for m in methods}
        near = {m: [] for m in methods}
        per_depth = {m: [] for m in methods}
        counts = {m: 0 for m in methods}
        truths = {m: [] for m in methods}
        for di, z0 in enumerate(depths):
            vw = plate_views(
                cam,
                cal.grid,
                uv,
                z0,
                tilt,
                jax.random.key(1000 * round(tilt / 15) + di + 10000 * (args.seed - 1)),
                rng,
                kernel=args.kernel,
                white=white,
            )
            if keep is not None:
                np.save(keep / "views" / f"t{tilt:02.0f}_z{z0:+03.0f}.npy", np.asarray(vw))
            for m in methods:
                e, n, tr = errors(
                    cal,
                    vw,
                    uv,
                    z0,
                    tilt,
                    m,
                    jax.random.key(di),
                    windows,
                    overlaps,
                    kernel=args.kernel,
                    sweep=args.sweep,
                )
                errs[m].append(e)
                truths[m].append(tr)
                counts[m] += n
                if e.size >= 3:
                    per_depth[m].append(np.std(e))
                if abs(z0) <= 5:
                    near[m].append(e)
                print(
                    f"  tilt {tilt:4.0f}° z0 {z0:+5.0f} mm {m:12s}: {n:3d} points, "
                    f"bias {np.mean(e) / ml:+.3f}, "
                    f"std {np.std(e) / ml:.3f} microlenses",
                    flush=True,
                )
        for m in methods:
            e = np.concatenate(errs[m])
            nb = np.concatenate(near[m]) if near[m] else np.zeros(0)
            tr = np.concatenate(truths[m])
            near15 = np.abs(tr) <= 15.5
            scale = np.polyfit(tr[near15], e[near15], 1)[0] if near15.sum() >= 3 else np.nan
            rows.append(
                (
                    tilt,
                    m,
                    np.std(e) / ml,
                    np.mean(per_depth[m]) / ml if per_depth[m] else np.nan,
                    np.mean(nb) / ml if nb.size else np.nan,
                    counts[m],
                    100 * scale,
                )
            )
    print(
        f"\nFig. 4 ({args.lattice}, crop {crop[0]}×{crop[1]} lenslets, {len(uv)} perspectives, "
        f"{args.kernel} views, depths {depths} mm)"
    )
    print(
        "tilt  method        std, all points  mean per-depth std  paper   bias |z0|≤5 mm   points  "
        "scale error % (|z0| ≤ 15)  (microlenses)"
    )
    for tilt, m, s, sd, b, n, sc in rows:
        print(
            f"{tilt:4.0f}  {m:12s}  {s:15.3f}  {sd:18.3f}  {PAPER[tilt]:.3f}  "
            f"{b:+14.3f}   {n:6d}  {sc:+8.3f}"
        )
    return rows


if __name__ == "__main__":
    main()
