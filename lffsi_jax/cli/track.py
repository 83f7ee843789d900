"""``lffsi track PARTICLE_FRAMES --calibration CAL | --camera camera.toml --out DIR``: particle
tracks (PTV) through a sequence of particle frames, and their velocities binned on the PIV grid.

PARTICLE_FRAMES are the same inputs as ``lffsi flow`` takes (raw frames decoded with the
lenslet grid of ``--calibration``, or perspective views in a ``.nc`` / ``.npy`` file or a folder
of ``.npy``). Per frame, the known tracks are predicted into it by a polynomial through their
last ``--fit-frames`` frames and their particles refined there through the camera model; new
particles are then sought in the frame's MART volume, fitted likewise, and all are linked to the
tracks one-to-one within ``--search-radius`` (Shake-The-Box). ``--predictor piv`` first runs
``lffsi flow``'s MART + PIV and uses its displacement to start new tracks. The merged-particle
cull and split, the temporal check and the bins take ``lffsi run``'s ``[tracking]`` keys as
flags (``--max-intensity-ratio``, ``--split``, ``--outlier-sigma``, ``--max-sigma-ratio``,
``--bin-weights``, ``--bin-statistic``, ``--max-chi2``, ``--robust-depth``, ``--median-test``,
``--bin-guide``; ``--no-shake``). With ``--predictor piv`` the MART + PIV field also carries each
track point's u and v to its bin centre (``--bin-guide uv``, the default; ``none``: the tracks
alone).

Writes ``DIR/tracks.nc`` (``position``, ``velocity``, ``acceleration`` (track, frame, xyz) in
mm, mm/frame, mm/frame², NaN where a track is absent; ``u``, ``v``, ``w`` in mm/frame and
``count`` per bin on coordinates x, y, z in mm, one entry per frame pair like ``flow.nc``; the
track statistics as attributes) and ``DIR/tracks.vtp`` (polylines for ParaView).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lffsi_jax.cli.flow import particle_inputs
from lffsi_jax.track import COVARIANCES, GUIDES

# track.TrackSettings field → argument (flag --search-radius etc.)
TRACK_FLAGS = {
    "search_radius_mm": "search_radius",
    "init_radius_mm": "init_radius",
    "max_gap": "max_gap",
    "min_length": "min_length",
    "fit_frames": "fit_frames",
    "outlier_sigma": "outlier_sigma",
    "max_sigma_ratio": "max_sigma_ratio",
    "bin_weights": "bin_weights",
    "bin_statistic": "bin_statistic",
    "max_chi2": "max_chi2",
    "robust_depth": "robust_depth",
    "median_test": "median_test",
    "bin_guide": "bin_guide",
}
# track.LocateSettings field → argument
LOCATE_FLAGS = {
    "max_intensity_ratio": "max_intensity_ratio",
    "split": "split",
    "covariance": "covariance",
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
        "--shake",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="new particles from the views less the known ones, fitted with them (default on)",
    )
    p.add_argument(
        "--max-intensity-ratio",
        type=float,
        default=None,
        help="flag fits brighter than this × the frame's median, merged pairs (default 1.5)",
    )
    p.add_argument(
        "--split",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="split a flagged fit in two where the views show two, else drop it (default off)",
    )
    p.add_argument(
        "--covariance",
        choices=COVARIANCES,
        default=None,
        help="each particle's 1σ: cluster-robust over the views × the fit's χ² (default "
        "views), or noise, sandwich, cr3, neighbours (README, lffsi track)",
    )
    p.add_argument(
        "--outlier-sigma",
        type=float,
        default=None,
        help="drop track points this many σ off their track's polynomial (default 0: off)",
    )
    p.add_argument(
        "--max-sigma-ratio",
        type=float,
        default=None,
        help="link no fit whose 1σ exceeds this × its frame's median (default 0: off)",
    )
    p.add_argument(
        "--bin-weights",
        choices=("equal", "inverse_variance"),
        default=None,
        help="weights of the track points in a bin (default equal)",
    )
    p.add_argument(
        "--bin-statistic",
        choices=("mean", "median", "linear"),
        default=None,
        help="a bin's value of its track points (default linear: a local linear fit of the "
        "points around its centre, evaluated there)",
    )
    p.add_argument(
        "--max-chi2",
        type=float,
        default=None,
        help="bin no track whose χ² exceeds this × the median track's (default 0: off)",
    )
    p.add_argument(
        "--robust-depth",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="velocities from a robust fit of each track's depth (default off)",
    )
    p.add_argument(
        "--median-test",
        type=float,
        default=None,
        help="bin no point failing the normalised median test by this (default 2; 0: off)",
    )
    p.add_argument(
        "--bin-guide",
        choices=GUIDES,
        default=None,
        help="with --predictor piv: the components whose bins the PIV field carries from each "
        "track point to the bin centre (default uv; none: the tracks alone)",
    )
    p.add_argument(
        "--predictor",
        choices=("tracks", "piv"),
        default="tracks",
        help="what moves a new particle: its established neighbours, or MART + PIV first",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _given(args, flags: dict) -> dict:
    return {k: getattr(args, d) for k, d in flags.items() if getattr(args, d) is not None}


def _flagged(err: ValueError, flags: dict) -> ValueError:
    """``err`` with the library's setting names turned into the flags ``flags`` name."""
    msg = str(err).split(" (got ")[0]
    for key, dest in flags.items():
        msg = msg.replace(key, "--" + dest.replace("_", "-"))
    return ValueError(msg)


def _link_settings(args):
    from lffsi_jax.track import TrackSettings

    try:
        return TrackSettings(**_given(args, TRACK_FLAGS))
    except ValueError as err:
        raise _flagged(err, TRACK_FLAGS) from None


def _build(args):
    """``track.tracking_settings`` with the linking, Shake-The-Box and fit flags."""
    from lffsi_jax.track import tracking_settings

    link, fit = _link_settings(args), _given(args, LOCATE_FLAGS)

    def build(los, **kw):
        try:
            return tracking_settings(los, link=link, shake=args.shake, locate_overrides=fit, **kw)
        except ValueError as err:
            raise _flagged(err, LOCATE_FLAGS) from None

    return build


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    import lffsi_jax.flow as flow
    from lffsi_jax.io.tracks import write_tracks
    from lffsi_jax.track import reconstruct_tracks

    if args.bin_guide not in (None, "none") and args.predictor != "piv":
        raise ValueError(
            f"--bin-guide {args.bin_guide} needs the PIV field it guides by: add --predictor piv"
        )
    settings, views_of, n, uv, los = particle_inputs(args, _build(args), lambda s: s.flow)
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
