"""``lffsi perspectives RAW --calibration CAL --out DIR``: perspective views of a raw frame."""

from __future__ import annotations

import argparse
from pathlib import Path

from lffsi_jax.io._atomic import atomic_write


def add_parser(sub) -> None:
    p = sub.add_parser(
        "perspectives",
        help="decode a raw plenoptic frame into perspective views (TIFF "
        "per view + multipage stack)",
        description="Decode RAW with the lenslet grid of a calibration file (written by `lffsi "
        "calibrate`), or of a white image fitted on the fly, and write one 32-bit float TIFF per "
        "view (view_u{u}_v{v}.tif) plus views.tif (all views, v-major) and views_uv.csv.",
    )
    p.add_argument("raw", type=Path, help="raw frame (TIFF or PNG)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--calibration", type=Path, help="calibration .npz (or a grid .npz from save_grid)"
    )
    src.add_argument("--white", type=Path, help="white image to fit the lenslet grid from")
    p.add_argument(
        "--dark", type=Path, default=None, help="dark image (subtracted from raw and white)"
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument(
        "--uv-radius", type=int, default=4, help="views u, v = -R … R pixels (default 4: 81 views)"
    )
    p.add_argument("--uv-step", type=float, default=1.0, help="angular step between views, px")
    p.add_argument(
        "--resample",
        type=int,
        default=None,
        help="samples per lenslet along s (default 1 rect, 2 hex)",
    )
    p.add_argument(
        "--devignette", action="store_true", help="divide by the white image (needs --white)"
    )


def _read(path: Path):
    import numpy as np

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    if path.suffix.lower() in (".tif", ".tiff"):
        from lffsi_jax.io.tiff import read_tiff

        return read_tiff(path).astype(np.float32)
    import imageio.v3 as iio

    try:
        img = iio.imread(path)
    except Exception as err:
        raise ValueError(f"{path}: cannot read image ({err})") from None
    if img.ndim == 3:
        img = img[..., :3].mean(axis=-1)
    if img.ndim != 2:
        raise ValueError(f"{path}: expected a 2D image, got shape {img.shape}")
    return img.astype(np.float32)


def run(args: argparse.Namespace) -> int:

    import numpy as np
    import tifffile

    import lffsi_jax.lightfield as lf
    from lffsi_jax.io.tiff import write_tiff

    if args.uv_radius < 0:
        raise ValueError("--uv-radius must be ≥ 0")
    if args.devignette and args.white is None:
        raise ValueError("--devignette needs --white")
    raw = _read(args.raw)
    dark = _read(args.dark) if args.dark else None
    white = _read(args.white) if args.white else None
    if args.calibration is not None:
        grid = lf.load_grid(args.calibration)
    else:
        grid = lf.fit_grid(white, dark, name=str(args.white))
    if raw.shape != grid.image_shape:
        raise ValueError(
            f"{args.raw}: shape {raw.shape} differs from the calibration's {grid.image_shape}"
        )
    r = np.arange(-args.uv_radius, args.uv_radius + 1) * args.uv_step
    vv, uu = np.meshgrid(r, r, indexing="ij")
    uv = np.stack([uu.ravel(), vv.ravel()], axis=-1).astype(np.float32)
    views, _ = lf.perspective_views(
        raw, grid, uv, resample=args.resample, dark=dark, white=white if args.devignette else None
    )
    views = np.asarray(views, dtype=np.float32)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for (u, v), img in zip(uv, views, strict=True):
        write_tiff(out / f"view_u{u:+g}_v{v:+g}.tif", img)
    atomic_write(out / "views.tif", lambda tmp: tifffile.imwrite(tmp, views))
    (out / "views_uv.csv").write_text(
        "index,u_px,v_px\n" + "".join(f"{i},{u:g},{v:g}\n" for i, (u, v) in enumerate(uv))
    )
    print(
        f"wrote {len(uv)} perspective views of {views.shape[2]}×{views.shape[1]} to "
        f"{out} ({grid.kind} grid, pitch {float(grid.pitch_px):.3f} px, "
        f"{int(grid.valid.sum())} valid lenslets)"
    )
    return 0
