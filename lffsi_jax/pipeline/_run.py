"""``run_pipeline``: synthesise-if-needed → calibrate → POD separation → surface per frame →
flow per frame pair → recomposition → outputs. Every per-frame result is written atomically
with a completion marker holding the hash of everything it depends on; a re-run skips what is
done (``force=True`` redoes it). Same config and seed → same numbers."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np

from lffsi_jax.pipeline import _files as F
from lffsi_jax.pipeline import _stages as S
from lffsi_jax.pipeline._config import RunConfig, resolve, stage_hash


class Inputs:
    """Resolved input paths of a run (``frames`` is a folder of TIFFs)."""

    def __init__(self, frames, white, dark, target, camera, frame_rate_hz, truth=None):
        self.frames, self.white, self.dark, self.target, self.camera = frames, white, dark, target, camera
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
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".tif", ".tiff") and not p.name.startswith("."))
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
    images = [(f, "frame") for f in frame_files(inp.frames)] + [(Path(f), "target image") for f in load_target(inp.target).files]
    if inp.dark is not None:
        images.append((inp.dark, "dark"))
    for f, what in images:
        img = read_tiff(f, bit_depth=bits)
        if not np.issubdtype(img.dtype, np.integer):
            raise ValueError(f"{f}: {what} has dtype {img.dtype}; raw frames must be integer ({bits}-bit in 16-bit TIFF)")
        if img.shape != white.shape:
            raise ValueError(f"{f}: {what} of shape {img.shape} differs from the white image's {white.shape}; "
                             "all frames must have one shape")
    if white.shape != (camera.height_px, camera.width_px):
        raise ValueError(f"{inp.white}: image {white.shape} does not match the camera's sensor "
                         f"{camera.height_px}×{camera.width_px} px ({inp.camera})")


def resolve_inputs(cfg: RunConfig, base: Path, out: Path, *, force: bool, quiet: bool) -> Inputs:
    """Real-data inputs, or the synthetic data set (written into ``out/data`` when needed)."""
    i = cfg.input
    if i.frames is not None:
        inp = Inputs(resolve(base, i.frames), resolve(base, i.white), resolve(base, i.dark), resolve(base, i.target),
                     resolve(base, i.camera), i.frame_rate_hz or 1.0)
        check_inputs(inp)
        return inp
    from lffsi_jax.pipeline._config import CONFIGS
    from lffsi_jax.synth._config import load_synth_config

    synth_path = resolve(base, i.synthetic) if i.synthetic else CONFIGS / "default_synth.toml"
    scfg = load_synth_config(synth_path)
    if i.n_frames is not None:
        scfg = scfg.model_copy(update={"sequence": scfg.sequence.model_copy(update={"n_frames": i.n_frames})})
    data = out / "data"
    key = stage_hash("synth", scfg.model_dump())
    if force or not F.is_done(data, key):
        from lffsi_jax.synth._dataset import write_dataset

        tmp = out / ".data.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        _log(quiet, f"synthesising {synth_path.name} ({scfg.sequence.n_frames} frames) into {data}")
        write_dataset(scfg, tmp, base=synth_path.parent, progress=not quiet)
        F.replace_dir(tmp, data)
        F.mark_done(data, key)
    return Inputs(data / "frames", data / "white.tif", data / "dark.tif", data / "target.toml", data / "camera.toml",
                  scfg.sequence.frame_rate_hz, truth=data / "truth" / "truth.nc")


def _log(quiet: bool, msg: str) -> None:
    if not quiet:
        print(f"[lffsi run] {msg}", flush=True)


def _fault(stage: str, index: int, hook) -> None:
    """Fault injection for resume tests: ``hook(stage, index)`` or LFFSI_FAIL_AFTER=N items."""
    if hook is not None:
        hook(stage, index)
    n = os.environ.get("LFFSI_FAIL_AFTER")
    if n is not None:
        _fault.count = getattr(_fault, "count", 0) + 1
        if _fault.count >= int(n):
            raise RuntimeError(f"LFFSI_FAIL_AFTER={n}: injected failure after {stage} {index}")


def run_pipeline(cfg: RunConfig, base: Path, config_text: str = "", *, out: str | Path | None = None,
                 force: bool = False, quiet: bool = False, hook=None) -> dict:
    """Run every stage; returns ``{"out": folder, "dataset": path, "summary": accuracy dict, "timings": ...}``."""
    import jax
    import jax.numpy as jnp

    from lffsi_jax.calib import load_calibration, view_grid
    from lffsi_jax.io.camera_file import load_camera
    from lffsi_jax.io.stacks import open_stack
    from lffsi_jax.io.tiff import read_tiff
    from lffsi_jax.pipeline._outputs import finished_result, recompose_and_write

    out = Path(out if out is not None else cfg.output.dir)
    timings: dict[str, float] = {}
    spans: dict[str, tuple[float, float]] = {}

    def _span(name, start):
        end = time.perf_counter()
        timings[name], spans[name] = end - start, (start, end)

    t0 = time.perf_counter()
    if cfg.input.frames is not None:  # validate real data before creating anything
        resolve_inputs(cfg, base, out, force=force, quiet=quiet)
    out.mkdir(parents=True, exist_ok=True)
    inp = resolve_inputs(cfg, base, out, force=force, quiet=quiet)
    _span("input", t0)
    checksums = {k: F.sha256(p) for k, p in inp.files().items()}
    files = frame_files(inp.frames)
    n = len(files)

    # calibration
    t = time.perf_counter()
    cal_path = out / "calibration.npz"
    h_cal = stage_hash("cal", cfg.calibration.model_dump(),
                       {k: v for k, v in checksums.items() if not k.startswith("frame/")})
    if force or not F.is_done(cal_path, h_cal):
        _log(quiet, "calibrating (lenslet grid + DLFC)")
        S.calibrate(inp.white, inp.dark, inp.target, inp.camera, cal_path, order=cfg.calibration.order,
                    uv_radius=cfg.calibration.uv_radius, quiet=quiet, z_order=cfg.calibration.z_order)
        F.mark_done(cal_path, h_cal)
    cal = load_calibration(cal_path)
    _span("calibrate", t)

    # POD separation of the raw frames
    t = time.perf_counter()
    sep = out / "separation"
    h_pod = stage_hash("pod", cfg.separation.model_dump(), cfg.seed, {k: v for k, v in checksums.items() if k.startswith("frame/")})
    if force or not F.is_done(sep / "particles.tif", h_pod):
        from lffsi_jax.separate import separate_stream

        _log(quiet, f"POD separation of {n} frames")
        res = separate_stream(open_stack(inp.frames), sep, modes=cfg.separation.modes, rule=cfg.separation.rule,
                              method=cfg.separation.method, key=jax.random.key(cfg.seed),
                              power_iters=cfg.separation.power_iters, out_dtype="float32", progress=not quiet)
        F.save_npz(sep / "pod.npz", sigma=np.asarray(res.pod.sigma), energy=np.asarray(res.pod.energy_fraction()),
                   k=np.array(res.k))
        F.mark_done(sep / "particles.tif", h_pod)
    _span("separate", t)

    camera = load_camera(inp.camera)
    white = read_tiff(inp.white).astype(np.float32)
    dark = None if inp.dark is None else read_tiff(inp.dark).astype(np.float32)
    uv = view_grid(cfg.views.uv_radius)
    surf_stack, part_stack = open_stack(sep / "surface.tif"), open_stack(sep / "particles.tif")

    # surface per frame
    t = time.perf_counter()
    h_surf = stage_hash("surface", h_cal, h_pod, cfg.views.model_dump(), cfg.surface.model_dump())
    for k in range(n):
        path = out / "frames" / f"surface_{k:05d}.npz"
        if not force and F.is_done(path, h_surf):
            continue
        views, st = S.views_of(surf_stack.read_frames(k, k + 1)[0], cal.grid, uv, dark=dark, white=white,
                               kernel=cfg.surface.view_kernel)
        pts = S.reconstruct_surface(views, st, uv, cal.dlfc, cfg.surface, jax.random.fold_in(jax.random.key(cfg.seed), k))
        F.save_npz(path, **pts)
        F.mark_done(path, h_surf)
        _log(quiet, f"surface frame {k}: {int(pts['valid'].sum())}/{pts['valid'].size} points")
        _fault("surface", k, hook)
    _span("surface", t)

    # flow: MART volume per frame, 3D PIV per pair
    t = time.perf_counter()
    bounds = cfg.flow.volume_mm
    if bounds is None:
        half = 0.9 * np.asarray(cal.dlfc.half_range[:2], float)
        bounds = (-half[0], half[0], -half[1], half[1], -0.6 * half.min(), 0.6 * half.min())
    view_shape = (int(cal.grid.n_t), int(cal.grid.n_s))
    grid, geom = S.flow_geometry(cal.dlfc, uv, view_shape, bounds, cfg.flow.voxel_mm,
                                  cfg.flow.geometry_tol_px)
    if min(grid.shape) < max(cfg.flow.windows):
        raise ValueError(f"flow.volume_mm: {grid.shape[::-1]} voxels (x, y, z) is smaller than the largest PIV "
                         f"window {max(cfg.flow.windows)}; enlarge flow.volume_mm or reduce flow.voxel_mm / flow.windows")
    h_vol = stage_hash("volume", h_cal, h_pod, cfg.views.model_dump(), cfg.flow.model_dump(), list(map(float, bounds)))
    for k in range(n):
        path = out / "frames" / f"volume_{k:05d}.npy"
        if not force and F.is_done(path, h_vol):
            continue
        views, _ = S.views_of(part_stack.read_frames(k, k + 1)[0], cal.grid, uv, white=white)
        vol = S.mart_volume(geom, views, iterations=cfg.flow.iterations, relaxation=cfg.flow.relaxation,
                            views_per_block=cfg.flow.views_per_block, blur=cfg.flow.view_blur_lenslets)
        F.atomic(path, lambda p, vol=vol: np.save(p, vol))
        F.mark_done(path, h_vol)
        _fault("volume", k, hook)
    for k in range(n - 1):
        path = out / "pairs" / f"flow_{k:05d}.npz"
        if not force and F.is_done(path, h_vol):
            continue
        va, vb = (np.load(out / "frames" / f"volume_{j:05d}.npy") for j in (k, k + 1))
        F.save_npz(path, **S.pair_flow(va, vb, grid, cfg.flow.windows, cfg.flow.overlaps))
        F.mark_done(path, h_vol)
        _log(quiet, f"flow pair {k}-{k + 1}")
        _fault("pair", k, hook)
    _span("flow", t)
    del jnp

    t = time.perf_counter()
    h_out = stage_hash("outputs", h_surf, h_vol, cfg.fsi.model_dump(), cfg.output.model_dump(), config_text, checksums)
    if not force and F.is_done(out / "report.md", h_out):  # everything is done: nothing to recompute
        result = finished_result(out)
    else:
        result = recompose_and_write(cfg, config_text, out, inp, camera, n, checksums, quiet=quiet,
                                     ideal=lambda pa, pb: S.ideal_flow(pa, pb, grid, cfg.flow.windows, cfg.flow.overlaps))
        F.mark_done(out / "report.md", h_out)
    _span("recompose_outputs", t)
    result["timings"], result["spans"] = timings, spans
    return result
