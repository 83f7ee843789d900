"""``lffsi flow PARTICLE_FRAMES --camera camera.toml | --calibration CAL --out DIR``: MART volumes
and 3D PIV vector fields from particle perspective views.

PARTICLE_FRAMES holds the particle images (e.g. after POD separation), either

* raw frames: a (multi-page) TIFF or a folder of TIFFs, such as ``lffsi separate``'s
  ``particles.tif``; they are decoded into the perspectives u² + v² ≤ ``--uv-radius``² with the
  lenslet grid of ``--calibration`` (after ``--dark`` / ``--white``; a hexagonal grid gives views
  resampled at half pitch along s, which the lines of sight follow); or perspective views:
* a NetCDF file with variable ``views`` ``(frame, view, t, s)`` and coordinates ``u``, ``v``
  ``(view,)`` (px from the microimage centre);
* a ``.npy`` file ``(n_frames, n_views, n_t, n_s)``, or a folder of ``.npy`` files, one
  ``(n_views, n_t, n_s)`` per frame (sorted by name); the perspectives are then a square
  ``√n_views × √n_views`` grid with u, v from −``--uv-radius`` to +``--uv-radius`` px.

A static background left in the frames (e.g. a plate in raw frames) is removed by
``--background min|median`` (per view pixel over all frames), a noise floor by ``--threshold``.
A volume outside the range the calibration was fitted on is refused.

Writes ``DIR/flow.nc`` (coordinates x, y, z in mm; u, v, w in mm/frame, and in mm/s with
``--frame-rate``; vorticity; valid; snr; one entry per consecutive frame pair),
``DIR/flow_pair_NNNN.vti`` (VTK image data for ParaView) and, with ``--save-volumes``,
``DIR/volumes.nc``. Files are written under a temporary name and renamed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def add_parser(sub) -> None:
    p = sub.add_parser(
        "flow",
        help="MART reconstruction + 3D PIV of particle perspective views",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "frames", type=Path, metavar="PARTICLE_FRAMES", help=".nc, .npy or folder of .npy"
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--calibration", type=Path, help="calibration file (DLFC) from lffsi calibrate"
    )
    src.add_argument("--camera", type=Path, help="camera.toml: exact ray-model lines of sight")
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument(
        "--volume",
        type=float,
        nargs=6,
        metavar=("X0", "X1", "Y0", "Y1", "Z0", "Z1"),
        help="reconstruction volume, mm (default: 90 %% of the field of view, depth ±30 %%)",
    )
    p.add_argument(
        "--voxel",
        type=float,
        default=None,
        help="voxel size, mm (default: the paper's 0.1, or the object-space lenslet where finer; "
        "coarser than a lenslet is refused: it aliases)",
    )
    p.add_argument(
        "--iterations", type=int, default=None, help="MART iterations (default: the paper's 8)"
    )
    p.add_argument(
        "--relaxation",
        type=float,
        default=None,
        help="MART relaxation μ (default: the paper's 0.8)",
    )
    p.add_argument(
        "--views-per-block", type=int, default=None, help="views per MART update (default √K)"
    )
    p.add_argument(
        "--windows",
        type=int,
        nargs="+",
        default=None,
        help="PIV windows per pass, voxels (default: the paper's 64 48 32 32, halved "
        "until they fit the volume)",
    )
    p.add_argument(
        "--overlaps",
        type=int,
        nargs="+",
        default=None,
        help="PIV overlaps per pass (default: the paper's 32 24 16 16, halved with the windows)",
    )
    p.add_argument(
        "--uv-radius",
        type=float,
        default=None,
        help="raw frames: perspectives u² + v² ≤ r² (default: the calibration's); .npy input: "
        "outermost u, v (default 4); px",
    )
    p.add_argument(
        "--dark", type=Path, default=None, help="raw frames: dark image subtracted first (TIFF)"
    )
    p.add_argument(
        "--white", type=Path, default=None, help="raw frames: white image for devignetting (TIFF)"
    )
    p.add_argument(
        "--background",
        choices=("none", "min", "median"),
        default="none",
        help="subtract each view pixel's minimum or median over the frames first (removes a static "
        "background such as a plate left in raw frames; median needs ≥ 3 frames)",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="intensity subtracted from every view pixel before MART (noise floor), view units",
    )
    p.add_argument(
        "--view-blur",
        type=float,
        default=None,
        metavar="LENSLETS",
        help="Gaussian σ (lenslets) applied to every view before MART (default: 0.8 for raw "
        "frames, whose in-focus particles light one lenslet per view; 0 for view files)",
    )
    p.add_argument(
        "--geometry-tol",
        type=float,
        default=None,
        help="allowed deviation of the per-slice affine line-of-sight "
        "model from the calibration, px",
    )
    p.add_argument("--save-volumes", action="store_true", help="also write the MART volumes")
    p.add_argument(
        "--frame-rate", type=float, default=None, help="frame rate, Hz (velocities in mm/s too)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _lines_of_sight(args):
    """The calibration (DLFC) or the exact camera of ``--calibration`` / ``--camera``."""
    if args.camera is not None:
        from lffsi_jax.io.camera_file import load_camera

        return load_camera(args.camera), None
    from lffsi_jax.calib import load_calibration

    cal = load_calibration(args.calibration)
    return cal, cal


def _image(path: Path | None, shape, name: str):
    if path is None:
        return None
    from lffsi_jax.io.tiff import read_tiff

    if not path.exists():
        raise FileNotFoundError(f"--{name} {path}: no such file")
    img = np.asarray(read_tiff(path), np.float32)
    if img.shape != tuple(shape):
        raise ValueError(
            f"--{name} {path}: image is {img.shape[1]}×{img.shape[0]} px but the frames are "
            f"{shape[1]}×{shape[0]} px"
        )
    return img


FLAGS = {
    "volume_mm": "--volume",
    "voxel_mm": "--voxel",
    "views_per_block": "--views-per-block",
    "view_blur": "--view-blur",
    "geometry_tol": "--geometry-tol",
    "uv_radius": "--uv-radius",
}


def _settings(args, build, los, **kw):
    """``build(los, **kw)`` (``flow.flow_settings`` or ``track.tracking_settings``) with the
    library's setting names in errors turned into flags."""
    try:
        return build(los, **kw)
    except ValueError as err:
        msg = str(err)
        for key, flag in FLAGS.items():
            msg = msg.replace(key, flag)
        source = args.calibration or args.camera
        raise ValueError(f"{msg} ({source})") from None


def particle_inputs(args, build, flow_part=lambda s: s):
    """What ``lffsi flow`` and ``lffsi track`` share: the particle frames, lines of sight and
    settings of the MART/PIV flags. ``build(los, raw=..., [n_views=...], **flow_overrides)``
    makes the command's settings, ``flow_part(settings)`` their ``flow.FlowSettings``.

    Returns ``(settings, views_of, n_frames, uv, lines_of_sight)``.
    """
    import lffsi_jax.flow as flow
    from lffsi_jax.io.frames import ViewFrames, open_particle_frames, square_uv

    frames = open_particle_frames(args.frames)
    los, cal = _lines_of_sight(args)
    raw = not isinstance(frames, ViewFrames)
    if not raw and (args.dark is not None or args.white is not None):
        raise ValueError(
            f"{args.frames}: --dark/--white apply to raw TIFF frames only "
            "(these are perspective views)"
        )
    if raw and cal is None:
        raise ValueError(
            f"{args.frames}: raw frames need --calibration (its lenslet "
            "grid decodes them into views)"
        )
    overrides = dict(
        volume_mm=tuple(args.volume) if args.volume else None,
        voxel_mm=args.voxel,
        iterations=args.iterations,
        relaxation=getattr(args, "relaxation", None),
        views_per_block=args.views_per_block,
        view_blur=args.view_blur,
        windows=tuple(args.windows) if args.windows else None,
        overlaps=tuple(args.overlaps) if args.overlaps else None,
        background=args.background,
        threshold=args.threshold,
        geometry_tol=args.geometry_tol,
        uv_radius=args.uv_radius,
    )
    if not raw:
        uv = (
            frames.uv
            if frames.uv is not None
            else square_uv(frames.shape[0], args.uv_radius or 4.0, str(args.frames))
        )
        settings = _settings(args, build, los, raw=False, n_views=frames.shape[0], **overrides)
        return settings, frames.read, frames.n, uv, los
    if tuple(frames.shape[1:]) != tuple(cal.grid.image_shape):
        raise ValueError(
            f"{args.frames}: frames are {frames.shape[2]}×{frames.shape[1]} px but the "
            f"calibration {args.calibration} is for "
            f"{cal.grid.image_shape[1]}×{cal.grid.image_shape[0]} px"
        )
    settings = _settings(args, build, cal, raw=True, **overrides)
    fs = flow_part(settings)
    dark, white = (
        _image(f, cal.grid.image_shape, n) for f, n in ((args.dark, "dark"), (args.white, "white"))
    )

    def views_of(i):
        return flow.raw_views(frames.read_frames(i, i + 1)[0], cal, fs, dark=dark, white=white)

    return settings, views_of, frames.n_frames, fs.uv, los


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    import lffsi_jax.flow as flow
    from lffsi_jax.io.fields import write_flow

    settings, views_of, n, uv, los = particle_inputs(args, flow.flow_settings)
    series = flow.reconstruct_pairs(
        views_of,
        n,
        uv,
        los,
        settings,
        keep_volumes=args.save_volumes,
        progress=lambda it: tqdm(it, desc="frame pairs", disable=args.quiet),
        name=str(args.frames),
    )
    ds = series.to_xarray(args.frame_rate)
    write_flow(args.out, ds, volumes=series.volumes_xarray() if args.save_volumes else None)
    print(
        f"wrote {n - 1} vector fields ({ds.sizes['x']}, {ds.sizes['y']}, {ds.sizes['z']} vectors "
        f"x, y, z; voxel {settings.voxel_mm:g} mm, windows {list(settings.windows)}) to {args.out}"
    )
    return 0
