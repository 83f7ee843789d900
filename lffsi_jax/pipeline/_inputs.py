"""The inputs of a run: real data checked before anything is written, or the synthetic data set
(written into ``RUN/data`` once, with a completion marker)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from lffsi_jax.pipeline import _files as F
from lffsi_jax.pipeline._config import InputCfg, RunConfig, builtin_config, resolve, stage_hash


class Inputs:
    """Resolved input paths of a run (``frames`` is a folder of TIFFs)."""

    def __init__(self, frames, white, dark, target, camera, frame_rate_hz, truth=None):
        self.frames, self.white, self.dark, self.target, self.camera = (
            frames,
            white,
            dark,
            target,
            camera,
        )
        self.frame_rate_hz, self.truth = frame_rate_hz, truth

    def files(self) -> dict[str, Path]:
        from lffsi_jax.calib import load_target

        out = {"white": self.white, "target": self.target, "camera": self.camera}
        if self.dark is not None:
            out["dark"] = self.dark
        for i, f in enumerate(load_target(self.target).files):
            out[f"target_image[{i}]"] = Path(f)
        for f in frame_files(self.frames):
            out[f"frame/{f.name}"] = f
        return out


def frame_files(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder of raw frames")
    files = sorted(
        p
        for p in folder.iterdir()
        if p.suffix.lower() in (".tif", ".tiff") and not p.name.startswith(".")
    )
    if len(files) < 2:
        raise ValueError(f"{folder}: needs at least 2 raw frames (.tif), found {len(files)}")
    return files


def check_inputs(inp: Inputs) -> None:
    """Validate the raw data before anything is written: files exist, frames are one shape,
    integer, within the camera's bit depth, and readable to the end (not truncated)."""
    from lffsi_jax.calib import load_target
    from lffsi_jax.io.camera_file import load_camera
    from lffsi_jax.io.tiff import read_tiff

    for role in ("white", "target", "camera"):
        p = getattr(inp, role)
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no such file (input.{role})")
    camera = load_camera(inp.camera)
    bits = int(camera.bit_depth)
    white = read_tiff(inp.white, bit_depth=bits)
    images = [(f, "frame") for f in frame_files(inp.frames)] + [
        (Path(f), "target image") for f in load_target(inp.target).files
    ]
    if inp.dark is not None:
        images.append((inp.dark, "dark"))
    for f, what in images:
        img = read_tiff(f, bit_depth=bits)
        if not np.issubdtype(img.dtype, np.integer):
            raise ValueError(
                f"{f}: {what} has dtype {img.dtype}; raw frames must be integer "
                f"({bits}-bit in 16-bit TIFF)"
            )
        if img.shape != white.shape:
            raise ValueError(
                f"{f}: {what} of shape {img.shape} differs from the white image's {white.shape}; "
                "all frames must have one shape"
            )
    if white.shape != (camera.height_px, camera.width_px):
        raise ValueError(
            f"{inp.white}: image {white.shape} does not match the camera's sensor "
            f"{camera.height_px}×{camera.width_px} px ({inp.camera})"
        )


def _real_inputs(i: InputCfg, base: Path) -> Inputs:
    """The ``[input]`` section's real-data paths, resolved against ``base`` and checked."""
    inp = Inputs(
        resolve(base, i.frames),
        resolve(base, i.white),
        resolve(base, i.dark),
        resolve(base, i.target),
        resolve(base, i.camera),
        i.frame_rate_hz or 1.0,
    )
    check_inputs(inp)
    return inp


def resolve_inputs(cfg: RunConfig, base: Path, out: Path, *, force: bool, quiet: bool) -> Inputs:
    """Real-data inputs, or the synthetic data set (written into ``out/data`` when needed)."""
    i = cfg.input
    if i.frames is not None:
        inp = _real_inputs(i, base)
        return inp
    from lffsi_jax.synth import load_synth_config, write_dataset

    synth_path = resolve(base, i.synthetic) if i.synthetic else builtin_config("default_synth.toml")
    scfg = load_synth_config(synth_path)
    if i.n_frames is not None:
        scfg = scfg.model_copy(
            update={"sequence": scfg.sequence.model_copy(update={"n_frames": i.n_frames})}
        )
    data = out / "data"
    key = stage_hash("synth", scfg.model_dump())
    if force or not F.is_done(data, key):
        tmp = out / ".data.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        if not quiet:
            print(
                f"[lffsi run] synthesising {synth_path.name} "
                f"({scfg.sequence.n_frames} frames) into {data}",
                flush=True,
            )
        write_dataset(scfg, tmp, base=synth_path.parent, progress=not quiet)
        F.replace_dir(tmp, data)
        F.mark_done(data, key)
    return Inputs(
        data / "frames",
        data / "white.tif",
        data / "dark.tif",
        data / "target.toml",
        data / "camera.toml",
        scfg.sequence.frame_rate_hz,
        truth=data / "truth" / "truth.nc",
    )


def describe_run(
    cfg: RunConfig, base: Path, source: Path | None, *, out: Path | None = None
) -> list[str]:
    """What ``lffsi run`` would do, after validating the config and its inputs (nothing is
    written): the config, the inputs, the frames, the output folder and the scheduler."""
    from lffsi_jax.synth import load_synth_config

    lines = [f"config: {source or builtin_config('default_run.toml')} (valid)"]
    i = cfg.input
    if i.frames is not None:
        inp = _real_inputs(i, base)
        lines += [
            f"real data: {len(frame_files(inp.frames))} frames in {inp.frames}, white {inp.white}, "
            f"dark {inp.dark}, target {inp.target}, camera {inp.camera} (all checked)"
        ]
    else:
        path = resolve(base, i.synthetic) if i.synthetic else builtin_config("default_synth.toml")
        scfg = load_synth_config(path)
        frames = i.n_frames or scfg.sequence.n_frames
        cam = scfg.camera
        lines += [
            f"synthetic data: {path} (valid): {frames} frames, camera {cam.file or cam.preset}"
            f"{f' cropped to {cam.crop[0]}×{cam.crop[1]} lenslets' if cam.crop else ''}"
        ]
    lines += [
        f"output: {Path(out if out is not None else cfg.output.dir).resolve()}",
        f"tasks: scheduler {cfg.compute.scheduler!r}"
        + (f", {cfg.compute.workers} workers" if cfg.compute.workers else ""),
    ]
    return lines
