"""Calibration for ``lffsi run`` through ``lffsi calibrate`` (until ``calib.calibrate`` lands)."""

from __future__ import annotations

import argparse
import contextlib
import io as _io
from pathlib import Path


def calibrate(white: Path, dark: Path | None, target: Path, camera: Path, out: Path, *, order: int,
              uv_radius: float | None, quiet: bool, z_order: int | None = None) -> str:
    """Run ``lffsi calibrate`` (its public entry point, through its own argument parser so every
    option it has keeps its default); returns its printed summary."""
    from lffsi_jax.cli import calibrate as cal_cli

    parser = argparse.ArgumentParser(prog="lffsi")
    cal_cli.add_parser(parser.add_subparsers(dest="command"))
    argv = ["calibrate", "--white", str(white), "--target", str(target), "--camera", str(camera), "--out", str(out),
            "--order", str(order)]
    if dark is not None:
        argv += ["--dark", str(dark)]
    if uv_radius is not None:
        argv += ["--uv-radius", str(uv_radius)]
    if z_order is not None:
        argv += ["--z-order", str(z_order)]
    ns = parser.parse_args(argv)
    buf = _io.StringIO()
    with contextlib.redirect_stdout(buf):
        cal_cli.run(ns)
    if not quiet:
        print(buf.getvalue(), end="")
    return buf.getvalue()
