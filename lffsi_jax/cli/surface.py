"""``lffsi surface FRAMES --calibration CAL --out DIR``: surface point clouds by disparity bundling.

Per frame (FRAMES may name TIFF files and/or folders of ``*.tif``/``*.tiff``) it writes
``DIR/<frame>/points.csv`` (``x_mm,y_mm,z_mm,residual,confidence``; valid points only),
``points.vtp`` (VTK PolyData) and the fitted surface ``surface.vts`` + ``surface.npz``
(smoothness-regularised height grid with its maximum principal curvature), or a note in
``status.txt`` when no point survived (e.g. no texture, or a plate on the focal plane).
``<frame>`` is the file stem for a single-image TIFF and ``<stem>_<page>`` (page index from 0,
5 digits, e.g. ``surface_00003``) for each page of a multi-page TIFF such as the ``surface.tif``
that ``lffsi separate`` writes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def _ints(text: str) -> tuple[int, ...]:
    try:
        vals = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from None
    if not vals or min(vals) < 4:
        raise argparse.ArgumentTypeError(f"window sizes must be integers ≥ 4, got {text!r}")
    return vals


def add_parser(sub) -> None:
    p = sub.add_parser(
        "surface",
        help="reconstruct surface point clouds from raw plenoptic frames (disparity bundling)",
        description="Decode each frame into perspective views with the calibration's lenslet "
        "grid, correlate the centre view with every other view (multigrid window "
        "deformation), keep disparities with SNR above --snr, fit a RANSAC line through the "
        "origin per window (outliers beyond --ransac-threshold microlenses), triangulate the "
        "inlier bundle with the inverse DLFC, drop textureless windows (--min-texture) and "
        "points off the plane of their neighbours (--outlier-threshold) and fit a smooth "
        "surface. Writes DIR/<frame>/points.csv, points.vtp, surface.vts, surface.npz, where "
        "<frame> is the file stem of a single-image TIFF and <stem>_<page> (page index from "
        "0, 5 digits, e.g. surface_00003) for each page of a multi-page TIFF (e.g. the "
        "surface.tif of `lffsi separate`).",
    )
    p.add_argument(
        "frames",
        type=Path,
        nargs="+",
        help="raw frames: TIFF files (single- or multi-page) and/or folders of them",
    )
    p.add_argument(
        "--calibration", type=Path, required=True, help="calibration .npz from `lffsi calibrate`"
    )
    p.add_argument(
        "--out", type=Path, required=True, help="output folder (one sub-folder per frame)"
    )
    p.add_argument(
        "--snr", type=float, default=4.0, help="minimum correlation peak ratio (default 4)"
    )
    p.add_argument(
        "--ransac-threshold",
        type=float,
        default=0.2,
        help="RANSAC inlier distance, microlens units (default 0.2)",
    )
    p.add_argument(
        "--min-inlier-fraction",
        type=float,
        default=0.5,
        help="fewest inliers / views for a point to be kept (default 0.5)",
    )
    p.add_argument(
        "--min-texture",
        type=float,
        default=0.1,
        help="smallest window texture (structure-tensor eigenvalue relative to the frame's mean, "
        "~1 typical; default 0.1; 0 disables)",
    )
    p.add_argument(
        "--outlier-threshold",
        type=float,
        default=2.0,
        help="outlier test of each point's depth against the plane through its neighbours "
        "(normalised residual; default 2; 0 disables)",
    )
    p.add_argument(
        "--icgn", action="store_true", help="refine every disparity by IC-GN (slower, more precise)"
    )
    p.add_argument(
        "--smooth",
        type=float,
        default=1.0,
        help="smoothness weight λ of the fitted surface, mm² (default 1; 0: bilinear fit)",
    )
    p.add_argument(
        "--grid", type=int, default=32, help="fitted-surface nodes per axis (default 32)"
    )
    p.add_argument(
        "--uv-radius",
        type=float,
        default=None,
        help="use perspectives with u²+v² ≤ R² px (default: the calibration's views)",
    )
    p.add_argument(
        "--windows",
        type=_ints,
        default=None,
        help="correlation windows per pass, px (default 32,16,16, halved until they fit the views)",
    )
    p.add_argument(
        "--overlaps",
        type=_ints,
        default=None,
        help="window overlaps per pass (default: half the windows)",
    )
    p.add_argument(
        "--max-sigma-z",
        type=float,
        default=1.0,
        help="flag points whose depth uncertainty exceeds this, mm (default 1; near the focal "
        "plane depth is ill-posed)",
    )
    p.add_argument("--dark", type=Path, default=None, help="dark image subtracted from every frame")
    p.add_argument(
        "--white",
        type=Path,
        default=None,
        help="white image: views are devignetted by it (as `lffsi run` does); default none",
    )
    p.add_argument(
        "--view-kernel",
        choices=("gaussian", "bilinear"),
        default="gaussian",
        help="how views are sampled from the raw frame: a Gaussian of σ 0.7 px, the same angular "
        "footprint in every lenslet (default; Fig. 4 std 0.32 → 0.18 microlenses at 0°), "
        "or bilinear interpolation",
    )
    p.add_argument("--seed", type=int, default=0, help="RANSAC seed")


def _frame_files(items: list[Path]) -> list[tuple[str, Path, int | None]]:
    """(output folder name, file, page or None) per frame: a single-image TIFF is one frame named by
    its stem; page i of a multi-page TIFF is ``<stem>_<i:05d>``."""
    from lffsi_jax.io.stacks import open_stack

    files: list[Path] = []
    for item in items:
        if item.is_dir():
            found = sorted(
                f
                for f in item.iterdir()
                if f.suffix.lower() in (".tif", ".tiff")
                and f.is_file()
                and not f.name.startswith(".")
            )
            if not found:
                raise ValueError(f"{item}: folder holds no .tif/.tiff frames")
            files += found
        elif item.is_file():
            files.append(item)
        else:
            raise FileNotFoundError(f"{item}: no such file or folder")
    frames: list[tuple[str, Path, int | None]] = []
    for f in files:
        with open_stack(f) as st:
            n = st.n_frames
        frames += [(f.stem, f, None)] if n == 1 else [(f"{f.stem}_{i:05d}", f, i) for i in range(n)]
    names = [name for name, _, _ in frames]
    if len(set(names)) != len(names):
        dup = sorted({x for x in names if names.count(x) > 1})
        raise ValueError(
            f"two frames share the output folder name {dup[0]!r} (file stem, or stem_page of a "
            "multi-page TIFF); rename or process them separately"
        )
    return frames


def _read_frame(f: Path, page: int | None):
    from lffsi_jax.io.stacks import open_stack
    from lffsi_jax.io.tiff import read_tiff

    if page is None:
        return read_tiff(f).astype(np.float32)
    with open_stack(f) as st:
        return np.asarray(st.read_frames(page, page + 1)[0], np.float32)


def _image(path: Path | None, shape, flag: str):
    from lffsi_jax.io.tiff import read_tiff

    if path is None:
        return None
    img = read_tiff(path).astype(np.float32)
    if img.shape != tuple(shape):
        raise ValueError(
            f"{flag} {path}: shape {img.shape} differs from the calibration's {tuple(shape)}"
        )
    return img


def settings_from_args(args, cal):
    """The surface settings of these flags (``structure.surface_settings``: the library's
    defaults for everything not given)."""
    from lffsi_jax.structure import surface_settings

    for name, val, lo in (
        ("--snr", args.snr, 0.0),
        ("--ransac-threshold", args.ransac_threshold, 1e-9),
        ("--smooth", args.smooth, 0.0),
        ("--max-sigma-z", args.max_sigma_z, 1e-9),
    ):
        if not val >= lo:
            raise ValueError(f"{name} must be ≥ {lo:g}, got {val}")
    if not 0.0 <= args.min_inlier_fraction <= 1.0:
        raise ValueError(
            f"--min-inlier-fraction must lie in [0, 1], got {args.min_inlier_fraction}"
        )
    if args.grid < 3:
        raise ValueError(f"--grid must be at least 3, got {args.grid}")
    try:
        return surface_settings(
            cal,
            uv_radius=args.uv_radius,
            view_kernel=args.view_kernel,
            max_sigma_z_mm=args.max_sigma_z,
            windows=args.windows,
            overlaps=args.overlaps,
            snr_threshold=args.snr,
            ransac_threshold=args.ransac_threshold,
            min_inlier_fraction=args.min_inlier_fraction,
            icgn=args.icgn,
            min_texture=args.min_texture,
            outlier_threshold=args.outlier_threshold,
        )
    except ValueError as err:
        msg = str(err).replace("uv_radius", "--uv-radius").replace("windows", "--windows")
        raise ValueError(f"{msg} ({args.calibration})") from None


def run(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    from lffsi_jax.calib import load_calibration
    from lffsi_jax.io.pointcloud import write_points_csv, write_points_vtp, write_surface
    from lffsi_jax.structure import fit_surface, frame_key, reconstruct_frame

    cal = load_calibration(args.calibration)
    settings = settings_from_args(args, cal)
    files = _frame_files(args.frames)
    dark = _image(args.dark, cal.grid.image_shape, "--dark")
    white = _image(args.white, cal.grid.image_shape, "--white")
    for i, (name, f, page) in enumerate(tqdm(files, desc="surface", unit="frame")):
        where = f if page is None else f"{f} (page {page})"
        pc = reconstruct_frame(
            _read_frame(f, page),
            cal,
            settings,
            frame_key(args.seed, i),
            dark=dark,
            white=white,
            name=str(where),
        )
        out = args.out / name
        out.mkdir(parents=True, exist_ok=True)
        write_points_csv(out / "points.csv", pc.xyz, pc.residual, pc.confidence, pc.valid)
        write_points_vtp(out / "points.vtp", pc.xyz, pc.residual, pc.confidence, pc.valid)
        fit = fit_surface(pc, args.grid, args.smooth)
        if fit is not None:
            hg, curv = fit
            c = {k: curv[k] for k in ("k_max", "k1", "k2")}
            for suffix in (".vts", ".npz"):
                write_surface(
                    out / f"surface{suffix}", hg.x, hg.y, hg.z, curvature=c, support=hg.support
                )
            status = f"{pc.n_valid} valid points of {pc.valid.size} windows"
        else:
            status = (
                f"{pc.n_valid} valid points of {pc.valid.size} windows: no surface "
                "fitted (no texture, too little disparity (plate on the focal plane), "
                "or the wrong calibration)"
            )
            tqdm.write(f"lffsi surface: {where}: {status}")
        (out / "status.txt").write_text(status + "\n")
    print(f"wrote {len(files)} frame folder(s) to {args.out}")
    return 0
