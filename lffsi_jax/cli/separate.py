"""``lffsi separate STACK --out DIR``: POD separation of a stack into surface and particle stacks.

Writes ``surface.tif`` and ``particles.tif`` (the input's dtype, or float32 with ``--float32``),
the singular-value spectrum (``spectrum.csv``, ``spectrum.npy``, ``spectrum.png``) and
``report.md``. Every file is written under a temporary name and renamed when complete. The work
is ``separate.separate_stack``; this module parses the flags, calls it and writes the report.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "separate",
        help="separate surface and particle images by POD",
        description="POD separation (Mendez et al. 2017) of an image stack: surface = first "
        "K modes, particles = the rest (clipped at 0). The default --algorithm robust "
        "recomputes the K modes from particle-free frames (--iterations passes), puts the "
        "particles' temporal mean back into the particle stack and soft-thresholds it at "
        "--threshold × its per-pixel noise σ; --algorithm pod is the plain POD. STACK: a "
        "folder of TIFFs, a multi-page TIFF, a .npy file or a .zarr array; it is streamed in "
        "pixel blocks, so it may exceed memory.",
    )
    p.add_argument("stack", type=Path, help="input stack")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--modes", default="auto", help="number of surface modes K, or 'auto' (default)")
    p.add_argument(
        "--rule",
        default="knee",
        choices=["mendez", "knee", "energy"],
        help="automatic mode rule (with --modes auto; default knee: the end of the "
        "surface modes' high-energy head)",
    )
    p.add_argument(
        "--method",
        default="auto",
        choices=["auto", "snapshots", "rsvd"],
        help="decomposition (default auto: fewer FLOPs)",
    )
    p.add_argument(
        "--block-size", type=int, default=None, help="pixels per block (default: ~32 MB blocks)"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="PRNG seed of the randomized SVD (default 0)"
    )
    p.add_argument(
        "--power-iters", type=int, default=1, help="rSVD power iterations (default 1: 3 passes)"
    )
    p.add_argument(
        "--float32", action="store_true", help="write float32 stacks instead of the input dtype"
    )
    p.add_argument(
        "--renormalise", action="store_true", help="scale particles to the input's maximum"
    )
    p.add_argument(
        "--algorithm",
        default="robust",
        choices=["robust", "pod"],
        help="robust (default: particle-free modes, particle mean restored, soft threshold) "
        "or pod (plain POD)",
    )
    p.add_argument(
        "--iterations",
        type=int,
        default=3,
        help="robust: re-estimations of the surface modes, one streamed POD each (default 3)",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=1.0,
        help="robust: particle soft threshold in units of the per-pixel "
        "noise σ (default 1; 0: none)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _modes(value: str) -> int | str:
    if value == "auto":
        return "auto"
    try:
        k = int(value)
    except ValueError:
        raise ValueError(f"--modes: expected 'auto' or a positive integer, got {value!r}") from None
    if k < 1:
        raise ValueError(f"--modes: expected a positive integer, got {k}")
    return k


def settings_from_args(args: argparse.Namespace):
    """The ``SeparateSettings`` of these flags; errors name the flag."""
    from lffsi_jax.separate import SeparateSettings

    modes = _modes(str(args.modes))
    try:
        return SeparateSettings(
            modes=modes,
            rule=args.rule,
            algorithm=args.algorithm,
            method=args.method,
            iterations=args.iterations,
            threshold=args.threshold,
            power_iters=args.power_iters,
            seed=args.seed,
            block_size=args.block_size,
            renormalise=args.renormalise,
            out_dtype="float32" if args.float32 else "same",
        )
    except ValueError as err:
        msg = str(err)
        for field in ("block_size", "power_iters", "iterations", "threshold", "seed"):
            msg = msg.replace(f"SeparateSettings.{field}", "--" + field.replace("_", "-"))
        raise ValueError(msg) from None


def run(args: argparse.Namespace) -> int:
    from lffsi_jax.io.separation import write_report, write_spectrum
    from lffsi_jax.io.stacks import open_stack
    from lffsi_jax.separate import separate_stack
    from lffsi_jax.viz import pod_spectrum

    settings = settings_from_args(args)
    stack = open_stack(args.stack)
    res = separate_stack(stack, settings, args.out, progress=not args.no_progress)
    write_spectrum(args.out, res.pod.sigma, res.pod.energy_fraction())
    pod_spectrum(res.pod.sigma, res.k, args.out / "spectrum.png")
    write_report(
        args.out,
        res,
        name=stack.name,
        shape=stack.shape,
        dtype=str(stack.dtype),
        out_dtype="float32" if args.float32 else str(stack.dtype),
    )
    print(
        f"lffsi separate: K = {res.k} surface modes ({res.settings.algorithm}, {res.pod.method}); "
        f"wrote {args.out}"
    )
    return 0
