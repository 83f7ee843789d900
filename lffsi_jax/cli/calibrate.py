"""``lffsi calibrate``: white image + dot-target images → lenslet grid + DLFC calibration file."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="fit the lenslet grid and the DLFC polynomial from a white image and dot-target images",
        description="Fit the lenslet grid to the white image, decode every target image into perspective "
        "views, detect and index the dots, fit the DLFC polynomial (s, t) = P(x, y, z, u, v) and write one "
        "calibration file (.npz: grid, DLFC coefficients, per-depth/per-view RMS, camera, provenance). "
        "Prints the reprojection RMS per depth in lenslets (perspective-view pixels).",
    )
    p.add_argument("--white", type=Path, required=True, help="white (flat-field) image, TIFF")
    p.add_argument("--dark", type=Path, default=None, help="dark image, TIFF (subtracted first)")
    p.add_argument("--target", type=Path, required=True, help="target file (TOML: [target], [[positions]])")
    p.add_argument("--camera", type=Path, required=True, help="camera.toml")
    p.add_argument("--out", type=Path, required=True, help="calibration file to write (.npz)")
    p.add_argument("--order", type=int, choices=(3, 4), default=3, help="DLFC polynomial order (default 3)")
    p.add_argument("--z-order", type=int, default=None,
                   help="extra depth terms z^j·{1,x,y,u,v} up to this degree (> --order; 0: none). Default: "
                        "5 with order 3 when the target has ≥ 7 depths (removes the ±0.2-microlens depth "
                        "bias of a cubic in z), else 0")
    p.add_argument("--view-kernel", choices=("gaussian", "bilinear"), default="bilinear",
                   help="how the target views are sampled from the raw images (default bilinear; stored "
                        "in the calibration, which `lffsi surface` uses to place its own views)")
    p.add_argument("--uv-radius", type=float, default=None,
                   help="use integer perspectives with u²+v² ≤ R² px (default: min(5, 0.4 × microimage pitch))")


def run(args: argparse.Namespace) -> int:
    import jax.numpy as jnp
    import numpy as np

    from lffsi_jax.calib._calfile import save_calibration
    from lffsi_jax.calib._dlfc import default_z_order, fit_dlfc
    from lffsi_jax.calib._pipeline import (
        Correspondences,
        axis_shift,
        depth_correspondences,
        view_grid,
    )
    from lffsi_jax.calib._target import load_target
    from lffsi_jax.io.camera_file import load_camera
    from lffsi_jax.io.tiff import read_tiff
    from lffsi_jax.lightfield import aperture_radius, fit_grid, perspective_views

    camera = load_camera(args.camera)
    target = load_target(args.target)
    white = read_tiff(args.white).astype(np.float32)
    dark = None if args.dark is None else read_tiff(args.dark).astype(np.float32)
    try:
        grid = fit_grid(white, dark, lattice=camera.lattice.kind, name=str(args.white))
    except ValueError as err:
        msg = str(err)
        raise ValueError(msg if str(args.white) in msg else f"{args.white}: {msg}") from None
    radius = args.uv_radius if args.uv_radius is not None else min(5.0, 0.4 * float(grid.pitch_px))
    if not radius >= 1:
        raise ValueError(f"--uv-radius must be at least 1 px, got {radius}")
    uv = view_grid(radius)
    disk = aperture_radius(white if dark is None else white - dark, grid)
    axis_st = np.asarray(grid.to_st(camera.sensor_to_pixel(jnp.zeros(2))))
    aspect = float(camera.lattice.row_spacing / camera.lattice.pitch)
    sign = float(np.sign(camera.magnification))
    corr = []
    for f, z in zip(target.files, target.z_mm, strict=True):
        raw = read_tiff(f).astype(np.float32)
        if raw.shape != white.shape:
            raise ValueError(f"{f}: image shape {raw.shape} differs from the white image's {white.shape}")
        views, st = perspective_views(raw, grid, uv, dark=dark, white=white, kernel=args.view_kernel)
        c = depth_correspondences(np.asarray(views), np.asarray(st), uv, z, pitch_mm=target.pitch_mm,
                                  axis_st=axis_st, shifts=axis_shift(camera, z, uv), sign=sign,
                                  dark_dots=target.dark_dots, aspect=aspect, name=str(f))
        corr.append(c)
    c = Correspondences.concat(corr)
    z_order = args.z_order
    if z_order is None:
        z_order = default_z_order(args.order, np.unique(np.round(c.xyz[:, 2], 6)).size)
    try:
        model, report = fit_dlfc(c.xyz, c.uv, c.st, order=args.order, z_order=z_order)
    except ValueError as err:
        raise ValueError(f"{args.target}: {err}") from None
    inputs = {"white": args.white, "target": args.target, "camera": args.camera,
              **{f"position[{i}]": f for i, f in enumerate(target.files)}}
    if args.dark is not None:
        inputs["dark"] = args.dark
    save_calibration(args.out, grid=grid, dlfc=model, report=report, camera_toml=Path(args.camera).read_text(),
                     inputs=inputs, view_kernel=args.view_kernel, aperture_radius_px=disk)
    print(f"lenslet grid: {grid.n_s} × {grid.n_t} {grid.kind}, pitch {float(grid.pitch_px):.3f} px; "
          f"{len(uv)} perspectives (|uv| ≤ {radius:g} px); DLFC order {args.order}"
          f"{f' + depth terms to {z_order}' if z_order else ''}, "
          f"condition number {report.condition_number:.3g}")
    print("reprojection RMS (lenslets = perspective-view pixels):")
    print("    z_mm    points    rms")
    for z, n, r in zip(report.depths, report.points_per_depth, report.rms_per_depth, strict=True):
        print(f"  {z:+8.3f}  {n:8d}  {r:.4f}")
    print(f"  all       {c.xyz.shape[0]:8d}  {report.rms:.4f}")
    print(f"wrote {args.out}")
    return 0
