"""Particle location (PTV, issue 16): per-particle x, y, z error of MART-seeded candidates
refined by analysis-by-synthesis (``track.locate_particles``), against the MART peaks alone.

    python benchmarks/ptv_locate.py [--lenslets 80] [--ppm 0.05] [--cases exact crime dlfc]
        [--dlfc-model area|point] [--search SAMPLES MM] [--cluster 4] [--truth-start]

The Section 5.2 camera (Imperx B6620 + Table 1 optics) cropped to ``lenslets²``, 5 × 5
perspectives over u, v ∈ [−4, 4] px, particles uniform in a box of ±0.4 of the field laterally
and ±5 mm in depth at ``ppm`` particles per microlens. Cases:

* ``exact``: views rendered by ``flow.particle_views`` through the exact ray model (σ 0.7
  lenslets), 1 % noise; fitted through the same ray model;
* ``crime``: the inverse crime avoided: each view pixel integrates 3 × 3 rays over its
  sub-aperture (u, v ± 1/3 px) where the fit uses the chief ray, then a view blur σ 0.5
  lenslets and 2 % noise; fitted through the exact ray model;
* ``dlfc``: a synthetic raw dataset (``synth.write_dataset``: ray-traced particles, 256 rays,
  sensor noise, a dot target), calibrated from the dots (``calib.calibrate``), views decoded
  from the raw frame (``flow.raw_views``; MART blurs them by 0.8 lenslets, the fit takes them
  as decoded, σ start 0.3, with the pixel-area model: each view pixel is one lenslet's light);
  fitted through the fitted DLFC, from a depth search (48 samples over ±3 mm: the raw road's
  default, ``track.tracking_settings``; ``--search 0 3`` for none).

Matching: a located particle is the nearest true one within 2 lenslets laterally and 1.5 mm in
depth. Errors in microlenses (ml, object-space lenslets): σ = 1.4826 × median absolute
deviation (robust), and RMS; the MART peak column is the same particles' detected seeds (the
peer: what the voxel grid gives). Coverage: the fraction of matched particles whose error
lies within the fit's 1σ per axis (goal 68 ± 5 %; the default view-clustered covariance).
Found: matched true particles / true particles ≥ 4 lenslets inside the views.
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
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, measure, report

from lffsi_jax.flow import (
    MARTSettings,
    RayProjector,
    VolumeGrid,
    blur_views,
    fit_geometry,
    mart,
    particle_views,
)
from lffsi_jax.optics import crop, imperx_b6620
from lffsi_jax.track import LocateSettings, detect_particles, refine_particles

SIGMA = 0.7  # particle image σ of the synthetic views, lenslets


def uv_grid():
    u = np.linspace(-4.0, 4.0, 5, dtype=np.float32)
    return np.stack(np.meshgrid(u, u, indexing="xy"), -1).reshape(-1, 2)


def match(found, truth, lenslet):
    """Index of the matched true particle per found one (−1: none) within 2 lenslets
    laterally and 1.5 mm in depth."""
    scale = np.array([1.0, 1.0, 2 * lenslet / 1.5])
    d, i = cKDTree(truth * scale).query(found * scale, distance_upper_bound=2 * lenslet)
    return np.where(np.isfinite(d), i, -1)


def evaluate(name, fit, seeds, truth, lenslet, inner):
    """Error statistics of the valid fitted particles (and of their MART seeds)."""
    xyz, valid = np.asarray(fit.xyz), np.asarray(fit.valid)
    m = match(xyz, truth, lenslet)
    ok = valid & (m >= 0)
    err = xyz[ok] - truth[m[ok]]
    seed_err = seeds[ok] - truth[m[ok]]
    std = np.asarray(fit.std())[ok]
    robust = lambda e: 1.4826 * np.median(np.abs(e - np.median(e, axis=0)), axis=0)  # noqa: E731
    near = np.abs(truth[m[ok], 2]) <= 10
    out = dict(
        case=name,
        candidates=len(xyz),
        valid=int(valid.sum()),
        found=len(set(m[ok]) & set(np.flatnonzero(inner))) / max(int(inner.sum()), 1),
        ghosts=float(np.mean(m[valid] < 0)) if valid.any() else float("nan"),
        rms_mm=np.sqrt((err**2).mean(axis=0)),
        robust_mm=robust(err),
        seed_robust_mm=robust(seed_err),
        coverage=np.mean(np.abs(err) <= std, axis=0),
        z_robust_ml_z10=float(robust(err[near, 2:])[0]) / lenslet,
    )
    ml = lambda a: " ".join(f"{v / lenslet:.3f}" for v in a)  # noqa: E731
    print(
        f"| {name} | {out['candidates']} → {out['valid']} | {100 * out['found']:.0f} % | "
        f"{100 * out['ghosts']:.0f} % | {ml(out['robust_mm'])} | {ml(out['rms_mm'])} | "
        f"{ml(out['seed_robust_mm'])} | {' '.join(f'{100 * c:.0f}' for c in out['coverage'])} | "
        f"{out['z_robust_ml_z10']:.3f} |",
        flush=True,
    )
    return out


def locate(
    views, uv, proj, grid, geom, settings, floor, resample=1, block=5, mart_blur=0.0, start=None
):
    """MART (of the views less ``floor``, blurred by ``mart_blur``) → detection → refinement
    (of the views), timed (``measure``: one warm-up, one timed call); ``start``: fit from these
    positions (the truth) instead of the detected seeds."""
    ms = MARTSettings(iterations=8, relaxation=0.8, views_per_block=block, view_blur=mart_blur)
    thresholded = jnp.maximum(views - floor, 0.0)
    t_mart, vol = measure(lambda: mart(geom, thresholded, settings=ms).volume, repeat=1)
    seeds = detect_particles(vol, grid, settings) if start is None else np.asarray(start)
    t_fit, fit = measure(
        lambda: refine_particles(views, uv, proj, seeds, settings, resample=resample), repeat=1
    )
    report(f"  MART ({grid.shape[::-1]} voxels)", t_mart)
    report(f"  refine ({len(seeds)} candidates)", t_fit)
    return seeds, fit


def synthetic(case, lenslets, ppm, key, search, truth_start=False):
    cam = crop(imperx_b6620(), lenslets, lenslets)
    proj, uv, lens = RayProjector(cam), uv_grid(), float(cam.object_pitch)
    half = 0.4 * lenslets * lens
    box = np.array([[-half, half], [-half, half], [-5.0, 5.0]])
    n = round(ppm * lenslets**2)
    truth = np.asarray(
        box[:, 0] + jax.random.uniform(key, (n, 3)) * (box[:, 1] - box[:, 0]), np.float32
    )
    shape = (lenslets, lenslets)
    if case == "exact":
        views = particle_views(proj, uv, shape, truth, sigma_px=SIGMA, radius=4)
        noise = 0.01
    else:
        sub = np.array([-1 / 3, 0.0, 1 / 3], np.float32)
        offs = np.stack(np.meshgrid(sub, sub, indexing="xy"), -1).reshape(-1, 2)
        views = sum(
            particle_views(proj, uv + o, shape, truth, sigma_px=SIGMA, radius=4) for o in offs
        ) / len(offs)
        views = blur_views(views, 0.5)
        noise = 0.02
    peak = 1 / (2 * np.pi * SIGMA**2)
    views = views + noise * peak * jax.random.normal(jax.random.fold_in(key, 1), views.shape)
    floor = 3 * noise * peak  # MART gets the views less a noise floor; the fit the raw views
    grid = VolumeGrid.from_bounds((-half - 0.5, half + 0.5, -half - 0.5, half + 0.5, -6, 6), 0.15)
    geom = fit_geometry(proj, grid, uv, shape)
    settings = LocateSettings(threshold=0.05, sigma_px=SIGMA, **search)
    start = truth if truth_start else None
    seeds, fit = locate(views, uv, proj, grid, geom, settings, floor, start=start)
    inner = np.all(np.abs(truth[:, :2]) <= half - 4 * lens, axis=1)
    return evaluate(case, fit, seeds, truth, lens, inner)


def dlfc_case(lenslets, ppm, key, search, model="area", truth_start=False):
    """Raw synthetic dataset → calibration from dots → raw views → MART → fit via DLFC."""
    import xarray as xr

    from lffsi_jax import calib
    from lffsi_jax.flow import CallableProjector, flow_geometry, flow_settings, raw_views
    from lffsi_jax.io import load_camera, read_tiff
    from lffsi_jax.synth import SynthConfig, write_dataset

    lens = float(crop(imperx_b6620(), lenslets, lenslets).object_pitch)
    half = 0.4 * lenslets * lens
    cfg = {
        "camera": {"preset": "imperx_b6620", "crop": [lenslets, lenslets]},
        "sequence": {"n_frames": 1, "seed": int(jax.random.randint(key, (), 0, 1000))},
        "particles": {
            "density_ppm": ppm,
            "volume_mm": [[-half, half], [-half, half], [-5.0, 5.0]],
            "rays": 256,
            "kernel": "gaussian",
        },
        "flow": {"kind": "none"},
        "surface": {"kind": "none"},
        "target": {
            "enabled": True,
            "depths_mm": [-9.0, -6.0, -3.0, 0.0, 3.0, 6.0, 9.0],
            "samples_per_pixel": 8,
        },
        "output": {"components": False},
    }
    with tempfile.TemporaryDirectory() as tmp:
        ds = Path(tmp) / "ds"
        t0 = time.perf_counter()
        with jax.numpy_rank_promotion("allow"):
            write_dataset(SynthConfig.model_validate(cfg), ds, progress=False)
        print(f"  synthetic raw dataset: {time.perf_counter() - t0:.0f} s", flush=True)
        target = calib.load_target(ds / "target.toml")
        t0 = time.perf_counter()
        res = calib.calibrate(
            read_tiff(ds / "white.tif"),
            [read_tiff(f) for f in target.files],
            target,
            load_camera(ds / "camera.toml"),
            dark=read_tiff(ds / "dark.tif"),
        )
        cal = res.calibration()
        print(
            f"  calibration: {time.perf_counter() - t0:.0f} s, reprojection RMS "
            f"{float(res.report.rms):.3f} lenslets",
            flush=True,
        )
        dark = read_tiff(ds / "dark.tif").astype(np.float32)
        white = read_tiff(ds / "white.tif").astype(np.float32)
        fs = flow_settings(
            cal,
            uv_radius=3.0,
            volume_mm=(-half - 0.5, half + 0.5, -half - 0.5, half + 0.5, -6, 6),
            voxel_mm=0.15,
        )
        raw = read_tiff(ds / "frames" / "frame_00000.tif").astype(np.float32)
        views = np.asarray(raw_views(raw, cal, fs, dark=dark, white=white))
        with xr.open_dataset(ds / "truth" / "truth.nc", engine="h5netcdf") as t:
            truth = np.asarray(t.particle_position.values[0], np.float32)
    views = jnp.asarray(views)  # MART blurs them (0.8 lenslets); the fit takes them as decoded
    noise = np.median(np.abs(views - np.median(views))) / 0.6745
    views = views - np.median(views)
    grid, geom, resample = flow_geometry(cal, fs, fs.uv, views.shape[1:])
    proj = CallableProjector(cal.dlfc, pointwise=True)
    if model == "area":  # decoded views are lenslet-quantised (lffsi run's default)
        # the raw road's depth search (``tracking_settings``), unless --search says otherwise
        if "search_samples" not in search:
            search = dict(search, search_samples=48, search_mm=3.0)
        settings = LocateSettings(threshold=0.05, sigma_px=0.3, pixel_area=True, **search)
    else:  # before: point-sampled Gaussians, σ start 0.6, noise-only covariance
        settings = LocateSettings(threshold=0.05, sigma_px=0.6, covariance="noise", **search)
    seeds, fit = locate(
        views,
        jnp.asarray(fs.uv),
        proj,
        grid,
        geom,
        settings,
        3 * noise,
        resample,
        fs.views_per_block,
        0.8,
        truth if truth_start else None,
    )
    inner = np.all(np.abs(truth[:, :2]) <= half - 4 * lens, axis=1)
    return evaluate("dlfc", fit, seeds, truth, lens, inner)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lenslets", type=int, default=80)
    ap.add_argument("--ppm", type=float, default=0.05)
    ap.add_argument("--cases", nargs="+", default=["exact", "crime", "dlfc"])
    ap.add_argument(
        "--dlfc-model",
        choices=["area", "point"],
        default="area",
        help="dlfc case: the pixel-area model (default) or the earlier point-sampled one",
    )
    ap.add_argument(
        "--search",
        nargs=2,
        type=float,
        metavar=("SAMPLES", "MM"),
        help="depth search before the fit: samples (0: none) and half-range, mm (default: "
        "LocateSettings' defaults)",
    )
    ap.add_argument(
        "--cluster",
        type=int,
        default=1,
        help="most particles fitted jointly per cluster of overlapping ones (1: one by one)",
    )
    ap.add_argument(
        "--truth-start",
        action="store_true",
        help="start the fit at the true positions instead of the MART seeds",
    )
    args = ap.parse_args(argv)
    search = dict(cluster=args.cluster)
    if args.search:
        search.update(search_samples=int(args.search[0]), search_mm=args.search[1])
    print(machine())
    print(f"{args.lenslets}² lenslets, {args.ppm} ppm, 25 views, cluster {args.cluster}")
    print(
        "| case | candidates → valid | found | ghosts | error σ (MAD) x y z, ml | RMS x y z, ml "
        "| MART peak σ x y z, ml | 1σ coverage x y z, % | z σ at abs(z) ≤ 10 mm, ml |\n"
        "|---|---|---|---|---|---|---|---|---|"
    )
    key = jax.random.key(0)
    out = []
    for case in args.cases:
        if case == "dlfc":
            out.append(
                dlfc_case(args.lenslets, args.ppm, key, search, args.dlfc_model, args.truth_start)
            )
        else:
            out.append(synthetic(case, args.lenslets, args.ppm, key, search, args.truth_start))
    return out


if __name__ == "__main__":
    main()
