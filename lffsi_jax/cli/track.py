"""``lffsi track PARTICLE_FRAMES --calibration CAL | --camera camera.toml --out DIR``: particle
tracks (PTV) through a sequence of particle frames, and their velocities binned on the PIV grid.

PARTICLE_FRAMES are the same inputs as ``lffsi flow`` takes (raw frames decoded with the
lenslet grid of ``--calibration``, or perspective views in a ``.nc`` / ``.npy`` file or a folder
of ``.npy``). Per frame, the known tracks are predicted into it by a polynomial through their
last ``--fit-frames`` frames and their particles refined there through the camera model; new
particles are then sought in the frame's MART volume, fitted likewise, and all are linked to the
tracks one-to-one within ``--search-radius`` (Shake-The-Box). ``--predictor piv`` first runs
``lffsi flow``'s MART + PIV and uses its displacement to start new tracks.

Writes ``DIR/tracks.nc`` (``position``, ``velocity``, ``acceleration`` (track, frame, xyz) in
mm, mm/frame, mm/frame², NaN where a track is absent; ``u``, ``v``, ``w`` in mm/frame and
``count`` per bin on coordinates x, y, z in mm, one entry per frame pair like ``flow.nc``; the
track statistics as attributes) and ``DIR/tracks.vtp`` (polylines for ParaView).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lffsi_jax.cli.flow import FLAGS, _image, _lines_of_sight

# track.TrackSettings field → argument (flag --search-radius etc.)
TRACK_FLAGS = {
    "search_radius_mm": "search_radius",
    "init_radius_mm": "init_radius",
    "max_gap": "max_gap",
    "min_length": "min_length",
    "fit_frames": "fit_frames",
}


def add_parser(sub) -> None:
    p = sub.add_parser(
        "track",
        help="particle tracking (PTV) through particle frames, binned on the PIV grid",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("frames", type=Path, metavar="PARTICLE_FRAMES", help="as for lffsi flow")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--calibration", type=Path, help="calibration file (DLFC)")
    src.add_argument("--camera", type=Path, help="camera.toml: exact ray-model lines of sight")
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument(
        "--volume",
        type=float,
        nargs=6,
        metavar=("X0", "X1", "Y0", "Y1", "Z0", "Z1"),
        help="tracking volume, mm (default: as lffsi flow)",
    )
    p.add_argument("--voxel", type=float, default=None, help="detection voxel, mm")
    p.add_argument("--iterations", type=int, default=None, help="MART iterations (default 8)")
    p.add_argument("--views-per-block", type=int, default=None, help="views per MART update")
    p.add_argument("--windows", type=int, nargs="+", default=None, help="PIV windows, voxels")
    p.add_argument("--overlaps", type=int, nargs="+", default=None, help="PIV overlaps, voxels")
    p.add_argument("--uv-radius", type=float, default=None, help="perspectives, px (as flow)")
    p.add_argument("--dark", type=Path, default=None, help="raw frames: dark image (TIFF)")
    p.add_argument("--white", type=Path, default=None, help="raw frames: white image (TIFF)")
    p.add_argument(
        "--background", choices=("none", "min", "median"), default="none", help="as lffsi flow"
    )
    p.add_argument("--threshold", type=float, default=None, help="noise floor, view units")
    p.add_argument("--view-blur", type=float, default=None, help="σ before MART, lenslets")
    p.add_argument("--geometry-tol", type=float, default=None, help="as lffsi flow, px")
    p.add_argument(
        "--search-radius", type=float, default=None, help="from a prediction, mm (default 0.3)"
    )
    p.add_argument(
        "--init-radius", type=float, default=None, help="for tracks seen once, mm (default 0.8)"
    )
    p.add_argument("--fit-frames", type=int, default=None, help="predictor frames (default 4)")
    p.add_argument("--max-gap", type=int, default=None, help="bridged frames (default 1)")
    p.add_argument(
        "--min-length", type=int, default=None, help="shorter tracks: ghosts (default 4 frames)"
    )
    p.add_argument(
        "--predictor",
        choices=("tracks", "piv"),
        default="tracks",
        help="what moves a new particle: its established neighbours, or MART + PIV first",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _link_settings(args):
    from lffsi_jax.track import TrackSettings

    given = {k: getattr(args, d) for k, d in TRACK_FLAGS.items() if getattr(args, d) is not None}
    try:
        return TrackSettings(**given)
    except ValueError as err:
        msg = str(err).split(" (got ")[0]
        for key, dest in TRACK_FLAGS.items():
            msg = msg.replace(key, "--" + dest.replace("_", "-"))
        raise ValueError(msg) from None


def _settings(args, los, link, **kw):
    """``track.tracking_settings`` with the library's setting names turned into flags."""
    from lffsi_jax.track import tracking_settings

    try:
        return tracking_settings(los, link=link, **kw)
    except ValueError as err:
        msg = str(err)
        for key, flag in FLAGS.items():
            msg = msg.replace(key, flag)
        raise ValueError(f"{msg} ({args.calibration or args.camera})") from None


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    import lffsi_jax.flow as flow
    from lffsi_jax.io.frames import ViewFrames, open_particle_frames, square_uv
    from lffsi_jax.io.tracks import write_tracks
    from lffsi_jax.track import reconstruct_tracks

    frames = open_particle_frames(args.frames)
    los, cal = _lines_of_sight(args)
    raw = not isinstance(frames, ViewFrames)
    if not raw and (args.dark is not None or args.white is not None):
        raise ValueError(f"{args.frames}: --dark/--white apply to raw TIFF frames only")
    if raw and cal is None:
        raise ValueError(f"{args.frames}: raw frames need --calibration (to decode them)")
    link = _link_settings(args)
    overrides = dict(
        volume_mm=tuple(args.volume) if args.volume else None,
        voxel_mm=args.voxel,
        iterations=args.iterations,
        views_per_block=args.views_per_block,
        view_blur=args.view_blur,
        windows=tuple(args.windows) if args.windows else None,
        overlaps=tuple(args.overlaps) if args.overlaps else None,
        background=args.background,
        threshold=args.threshold,
        geometry_tol=args.geometry_tol,
        uv_radius=args.uv_radius,
    )
    if raw:
        if tuple(frames.shape[1:]) != tuple(cal.grid.image_shape):
            raise ValueError(
                f"{args.frames}: frames are {frames.shape[2]}×{frames.shape[1]} px but the "
                f"calibration {args.calibration} is for {cal.grid.image_shape[1]}×"
                f"{cal.grid.image_shape[0]} px"
            )
        settings = _settings(args, cal, link, raw=True, **overrides)
        dark, white = (
            _image(f, cal.grid.image_shape, n)
            for f, n in ((args.dark, "dark"), (args.white, "white"))
        )
        uv, n = settings.flow.uv, frames.n_frames

        def views_of(i):
            f = frames.read_frames(i, i + 1)[0]
            return flow.raw_views(f, cal, settings.flow, dark=dark, white=white)
    else:
        uv = (
            frames.uv
            if frames.uv is not None
            else square_uv(frames.shape[0], args.uv_radius or 4.0, str(args.frames))
        )
        settings = _settings(args, los, link, raw=False, n_views=frames.shape[0], **overrides)
        views_of, n = frames.read, frames.n
    bar = lambda desc: lambda it: tqdm(it, desc=desc, disable=args.quiet)  # noqa: E731
    series = None
    if args.predictor == "piv":
        series = flow.reconstruct_pairs(
            views_of, n, uv, los, settings.flow, progress=bar("PIV pairs"), name=str(args.frames)
        )
    result = reconstruct_tracks(
        views_of, n, uv, los, settings, flow=series, progress=bar("frames"), name=str(args.frames)
    )
    write_tracks(args.out, result.tracks, result.bins, attrs=result.statistics)
    s = result.statistics
    print(
        f"wrote {s['n_tracks']} tracks ({s['n_long_tracks']} of ≥ {s['min_length']} frames, "
        f"mean length {s['mean_length']:.1f}; unmatched {100 * s['unmatched_fraction']:.0f} %, "
        f"ghosts {100 * s['ghost_fraction']:.0f} %) through {n} frames to {args.out}"
    )
    return 0
