"""``lffsi calibrate``: white image + dot-target images → lenslet grid + DLFC calibration file."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="fit the lenslet grid and the DLFC polynomial from a white "
        "image and dot-target images",
        description="Fit the lenslet grid to the white image, decode every target image into "
        "perspective views, detect and index the dots, fit the DLFC polynomial (s, t) = P(x, y, "
        "z, u, v) and write one calibration file (.npz: grid, DLFC coefficients, "
        "per-depth/per-view RMS, camera, provenance). Prints the reprojection RMS per depth in "
        "lenslets (perspective-view pixels) and writes CAL.report/ next to --out CAL.npz "
        "(report.json, grid/dot-count/residual figures), also when calibration fails.",
    )
    p.add_argument("--white", type=Path, required=True, help="white (flat-field) image, TIFF")
    p.add_argument("--dark", type=Path, default=None, help="dark image, TIFF (subtracted first)")
    p.add_argument(
        "--target", type=Path, required=True, help="target file (TOML: [target], [[positions]])"
    )
    p.add_argument("--camera", type=Path, required=True, help="camera.toml")
    p.add_argument("--out", type=Path, required=True, help="calibration file to write (.npz)")
    p.add_argument(
        "--order", type=int, choices=(3, 4), default=3, help="DLFC polynomial order (default 3)"
    )
    p.add_argument(
        "--z-order",
        type=int,
        default=None,
        help="extra depth terms z^j·{1,x,y,u,v} up to this degree (> --order; 0: none). Default: "
        "5 with order 3 when the target has ≥ 7 depths (removes the ±0.2-microlens depth "
        "bias of a cubic in z), else 0",
    )
    p.add_argument(
        "--view-kernel",
        choices=("gaussian", "bilinear"),
        default="bilinear",
        help="how the target views are sampled from the raw images (default bilinear; stored "
        "in the calibration, which `lffsi surface` uses to place its own views)",
    )
    p.add_argument(
        "--uv-radius",
        type=float,
        default=None,
        help="use integer perspectives with u²+v² ≤ R² px (default: "
        "min(5, 0.4 × microimage pitch))",
    )


def run(args: argparse.Namespace) -> int:
    from lffsi_jax.calib import (
        CalibrationError,
        calibrate,
        load_target,
        provenance_inputs,
        save_calibration,
    )
    from lffsi_jax.io.camera_file import load_camera
    from lffsi_jax.io.tiff import read_tiff
    from lffsi_jax.viz import calibration_report, report_folder

    camera = load_camera(args.camera)
    target = load_target(args.target)
    white = read_tiff(args.white)
    dark = None if args.dark is None else read_tiff(args.dark)
    images = [read_tiff(f) for f in target.files]
    folder = report_folder(args.out)
    try:
        result = calibrate(
            white,
            images,
            target,
            camera,
            dark=dark,
            order=args.order,
            z_order=args.z_order,
            uv_radius=args.uv_radius,
            name=str(args.white),
            view_kernel=args.view_kernel,
        )
    except CalibrationError as err:
        if err.result is not None:
            calibration_report(err.result, white, folder)
            raise CalibrationError(f"{err} (report: {folder}/)") from None
        raise
    save_calibration(
        args.out,
        grid=result.grid,
        dlfc=result.dlfc,
        report=result.report,
        camera_toml=Path(args.camera).read_text(),
        inputs=provenance_inputs(args.white, target, args.camera, args.dark),
        view_kernel=result.view_kernel,
        aperture_radius_px=result.aperture_radius_px,
    )
    calibration_report(result, white, folder)
    print(result.summary())
    print(f"wrote {args.out}")
    print(f"report: {folder}/")
    return 0
