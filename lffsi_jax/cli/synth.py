"""``lffsi synth CONFIG --out DIR``: render a synthetic plenoptic data set with its truth."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "synth",
        help="render a synthetic data set (raw frames, white, dark, target "
        "images, camera.toml, truth)",
        description="Render a synthetic plenoptic data set as a lab would record it: "
        "16-bit TIFF raw frames (camera bit-depth range), white and dark images, "
        "dot-target images with target.toml, camera.toml, and the ground truth in "
        "truth/truth.nc. See configs/ for the paper's cases.",
    )
    p.add_argument(
        "config", type=Path, help="synthetic-case TOML (e.g. configs/section52_vortex_plate.toml)"
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument("--frames", type=int, default=None, help="override [sequence] n_frames")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from lffsi_jax.synth._config import load_synth_config
    from lffsi_jax.synth._dataset import write_dataset

    cfg = load_synth_config(args.config)
    if args.frames is not None:
        if args.frames < 1:
            raise ValueError("--frames must be at least 1")
        cfg.sequence.n_frames = args.frames
    out = write_dataset(
        cfg,
        args.out,
        config_text=Path(args.config).read_text(),
        base=Path(args.config).parent,
        progress=not args.quiet,
    )
    print(f"wrote synthetic data set to {out}")
    return 0
