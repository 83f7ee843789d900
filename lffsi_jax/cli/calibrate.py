"""``lffsi calibrate``: white image + dot-target images → lenslet grid + DLFC calibration file."""

from __future__ import annotations

import argparse
from pathlib import Path

CENTRES = ("auto", "lattice", "per-lens")  # → calib.calibrate(centres="auto"|"lattice"|"per lens")


def order(text: str) -> int | str:
    """``--order`` value: an int, or ``auto``."""
    return text if text == "auto" else int(text)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="fit the lenslet grid and the DLFC polynomial from a white "
        "image and dot-target images",
        description="Fit the lenslet grid to the white image, decode every target image into "
        "perspective views, detect and index the dots, fit the DLFC polynomial (s, t) = P(x, y, "
        "z, u, v) and write one calibration file (.npz: grid, DLFC coefficients, "
        "per-depth/per-view RMS, camera, provenance). Prints the reprojection RMS per depth in "
        "lenslet pitches and writes CAL.report/ next to --out CAL.npz "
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
        "--order",
        type=order,
        choices=(3, 4, "auto"),
        default="auto",
        help="DLFC polynomial order: 3, 4 or auto (default): 3 or 4, whichever predicts "
        "held-out dots better (5 folds of whole dots; a distorting main lens needs 4)",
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
        "--centres",
        choices=CENTRES,
        default="auto",
        help="microimage centres the target views are decoded at: the lattice model's, each "
        "lens's own (per-lens), or auto (default): per lens where the measured centres leave "
        "the model by > 0.1 px RMS (a jittered array) and fit the dots better",
    )
    p.add_argument(
        "--uv-radius",
        type=float,
        default=None,
        help="use integer perspectives with u²+v² ≤ R² px (default: "
        "min(5, 0.4 × microimage pitch))",
    )


def run(args: argparse.Namespace) -> int:
    from lffsi_jax.pipeline import calibrate_files
    from lffsi_jax.viz import report_folder

    result = calibrate_files(
        args.camera,
        args.target,
        args.white,
        args.out,
        dark=args.dark,
        order=args.order,
        z_order=args.z_order,
        uv_radius=args.uv_radius,
        view_kernel=args.view_kernel,
        centres=args.centres.replace("-", " "),
    )
    folder = report_folder(args.out)
    print(result.summary())
    print(f"wrote {args.out}")
    print(f"report: {folder}/")
    return 0
