"""Calibration robustness: DLFC reprojection RMS of ``calib.calibrate`` on synthetic data sets
(``lffsi synth``) with another black level, dark subtraction, hot/clipped pixels and each target
variant, rectangular and hexagonal lenslets; and, for the sensor cases, the calibration before
this branch (``--peer PATH``: a checkout of the package before ``calib.calibrate``, run as
``lffsi calibrate`` in a subprocess) on the same files.

    python benchmarks/calib_robustness.py [--peer /path/to/old/checkout] [--only NAME ...]

Each case: 40×30-lenslet crop of the Table-1 camera, 5 target depths −20 … 20 mm, default
sampling (16 rays/px targets, 32 white). RMS in lenslets (= perspective-view pixels). Also the
true-model error: the fitted DLFC against ``optics.project`` of the rendering camera over the
observed points (a whole-lenslet renumbering of the grid removed), which the dot detection
cannot fake.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine

SENSOR = {
    "black level 64": {"sensor": {"dark_offset_counts": 64}},
    "black level 0, black card": {
        "sensor": {"dark_offset_counts": 0},
        "target": {"background": 0.0},
    },
    "dark-subtracted int16, black card": {
        "sensor": {"dark_offset_counts": 64, "dark_subtraction": "int16"},
        "target": {"background": 0.0},
    },
}
VARIANTS = {
    "hot + dead pixels 1e-3, saturation 2000": {
        "sensor": {
            "dark_offset_counts": 0,
            "hot_pixel_fraction": 1e-3,
            "dead_pixel_fraction": 1e-3,
            "saturation_counts": 2000,
        }
    },
    "dark dots": {"target": {"dots": "dark"}},
    "finite card (half 2 mm)": {"target": {"half_size_mm": 2.0}},
    "10 % dots missing": {"target": {"missing_fraction": 0.1}},
    "grid rotated 20°": {"target": {"rotation_deg": 20.0}},
    "card tilted 2°": {"target": {"tilt_deg": 2.0}},
    "file diameter +20 %": {"target": {"diameter_error": 0.2}},
    "z of +10 mm misstated by 0.1 mm": {"target": {"z_errors_mm": [0.0, 0.0, 0.0, 0.1, 0.0]}},
}


def config(kind: str, extra: dict):
    from lffsi_jax.synth import SynthConfig

    base = {
        "camera": {"crop": [40, 30], "lattice": kind},
        "sequence": {"n_frames": 1},
        "particles": None,
        "flow": {"kind": "none"},
        "surface": {"kind": "none"},
        "target": {"depths_mm": [-20.0, -10.0, 0.0, 10.0, 20.0]},
    }
    for k, v in extra.items():
        base[k] = {**base.get(k, {}), **v}
    return SynthConfig.model_validate(base)


def ours(d: Path, rotation_deg: float = 0.0) -> str:
    from lffsi_jax import calib, optics
    from lffsi_jax.io.camera_file import load_camera
    from lffsi_jax.io.tiff import read_tiff

    cam = load_camera(d / "camera.toml")
    tg = calib.load_target(d / "target.toml")
    t0 = time.perf_counter()
    try:
        r = calib.calibrate(
            read_tiff(d / "white.tif"),
            [read_tiff(f) for f in tg.files],
            tg,
            cam,
            dark=read_tiff(d / "dark.tif"),
        )
    except calib.CalibrationError as err:
        return f"FAILED ({err})"
    dt = time.perf_counter() - t0
    c = r.correspondences
    pred = np.asarray(calib.dlfc_map(r.dlfc, c.xyz, c.uv))
    a = np.deg2rad(rotation_deg)  # the world frame is the target's: turned by the grid rotation
    xyz = c.xyz @ np.array([[np.cos(a), np.sin(a), 0], [-np.sin(a), np.cos(a), 0], [0, 0, 1]])
    true = np.asarray(
        jax.vmap(optics.project, (None, 0, 0))(
            cam, jnp.asarray(xyz, jnp.float32), jnp.asarray(c.uv, jnp.float32)
        )
    )
    diff = pred - true
    model = float(np.sqrt(np.mean(np.sum((diff - np.rint(diff.mean(0))) ** 2, -1))))
    per = " ".join(f"{e:.3f}" for e in r.report.rms_per_depth)
    views = sum(int((dr.views.used > 0).sum()) for dr in r.depths if dr.views is not None)
    return (
        f"RMS {r.report.rms:.4f} (per depth {per}); DLFC − model {model:.4f}; "
        f"{len(c.xyz) - int(r.outliers.sum())} points, {views}/{len(r.uv) * len(r.depths)} views, "
        f"{int(r.outliers.sum())} outliers; {dt:.1f} s"
    )


def peer(d: Path, path: str) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable,
            "-m",
            "lffsi_jax.cli.main",
            "calibrate",
            "--white",
            str(d / "white.tif"),
            "--dark",
            str(d / "dark.tif"),
            "--target",
            str(d / "target.toml"),
            "--camera",
            str(d / "camera.toml"),
            "--out",
            f"{tmp}/cal.npz",
        ]
        p = subprocess.run(
            cmd,
            capture_output=True,
            text=True,
            cwd=tmp,  # not this checkout's package
            env={**os.environ, "PYTHONPATH": path},
        )
    if p.returncode:
        return "FAILED (" + p.stderr.strip().splitlines()[-1][:160] + ")"
    rms = next(line.split()[-1] for line in p.stdout.splitlines() if line.strip().startswith("all"))
    return f"RMS {rms}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--peer", default=None, help="package checkout before calib.calibrate (PYTHONPATH)"
    )
    ap.add_argument("--only", nargs="*", default=None)
    args = ap.parse_args()
    from lffsi_jax.synth import write_dataset

    print(machine())
    cases = [(k, n, e) for k in ("rectangular", "hexagonal") for n, e in SENSOR.items()]
    cases += [("rectangular", n, e) for n, e in VARIANTS.items()]
    with tempfile.TemporaryDirectory() as tmp:
        for kind, name, extra in cases:
            if args.only and name not in args.only:
                continue
            d = Path(tmp) / f"{kind}-{abs(hash(name))}"
            write_dataset(config(kind, extra), d, progress=False)
            rot = extra.get("target", {}).get("rotation_deg", 0.0)
            line = f"{kind:11s} | {name:40s} | ours: {ours(d, rot)}"
            if args.peer and name in SENSOR:
                line += f" | before: {peer(d, args.peer)}"
            print(line, flush=True)


if __name__ == "__main__":
    main()
