"""``run_pipeline``: inputs → calibration → POD separation → per-frame tasks (surface, MART
volume) and per-pair tasks (3D PIV) → recomposition → outputs.

Each stage calls its library driver. The per-item tasks run in this process or on Dask workers
(``[compute]``, see ``_executor``) and write their results into ``RUN/results.zarr`` by region,
each item's done flag last; every stage is keyed by the hash of everything it depends on, so a
rerun after a crash, Ctrl-C or a killed worker redoes only what is missing (``force=True``
redoes everything). The same config and seed give the same numbers on any scheduler.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from lffsi_jax.pipeline import _files as F
from lffsi_jax.pipeline._config import RunConfig, flow_settings, stage_hash, surface_settings
from lffsi_jax.pipeline._executor import run_tasks
from lffsi_jax.pipeline._inputs import frame_files, resolve_inputs
from lffsi_jax.pipeline._store import ItemStore
from lffsi_jax.pipeline._tasks import Context


def _log(quiet: bool, msg: str) -> None:
    if not quiet:
        print(f"[lffsi run] {msg}", flush=True)


def _calibrate(inp, cfg: RunConfig, out: Path, key: str, force: bool, quiet: bool):
    """Lenslet grid + DLFC (``calib.calibrate``) → ``RUN/calibration.npz`` and its report folder."""
    from lffsi_jax.calib import load_calibration
    from lffsi_jax.pipeline._calibration import calibrate_files

    path = out / "calibration.npz"
    if force or not F.is_done(path, key):
        _log(quiet, "calibrating (lenslet grid + DLFC)")
        c = cfg.calibration
        res = calibrate_files(
            inp.camera,
            inp.target,
            inp.white,
            path,
            dark=inp.dark,
            order=c.order,
            z_order=c.z_order,
            uv_radius=c.uv_radius,
        )
        if not quiet:
            print(res.summary())
            print(f"wrote {path}")
        F.mark_done(path, key)
    return path, load_calibration(path)


def _separate(inp, cfg: RunConfig, out: Path, key: str, n: int, force: bool, quiet: bool) -> Path:
    from lffsi_jax.io.stacks import open_stack
    from lffsi_jax.separate import SeparateSettings, separate_stack

    sep = out / "separation"
    if force or not F.is_done(sep / "particles.tif", key):
        s = cfg.separation
        _log(quiet, f"POD separation of {n} frames ({s.algorithm}, streamed passes)")
        settings = SeparateSettings(
            modes=s.modes,
            rule=s.rule,
            algorithm=s.algorithm,
            method=s.method,
            iterations=s.iterations,
            threshold=s.threshold,
            power_iters=s.power_iters,
            seed=cfg.seed,
            out_dtype="float32",
        )
        res = separate_stack(open_stack(inp.frames), settings, sep, progress=not quiet)
        F.save_npz(
            sep / "pod.npz",
            sigma=np.asarray(res.pod.sigma),
            energy=np.asarray(res.pod.energy_fraction()),
            k=np.array(res.k),
        )
        F.mark_done(sep / "particles.tif", key)
    return sep


def _background(sep: Path, mode: str, key: str, force: bool, quiet: bool) -> Path | None:
    from lffsi_jax.io.stacks import open_stack
    from lffsi_jax.pipeline._background import static_background

    path = sep / f"particle_background_{mode}.tif"
    if mode != "none" and (force or not F.is_done(path, key)):
        _log(
            quiet, f"static background of the particle frames ({mode} over time, one streamed pass)"
        )
        static_background(open_stack(sep / "particles.tif"), mode, path)
        F.mark_done(path, key)
    return None if mode == "none" else path


def _prepare_store(
    store: ItemStore, cal, surf, flw, n: int, keys: dict[str, str], force: bool
) -> None:
    """Create or reset the per-item groups; their shapes follow from the settings."""
    from lffsi_jax.correlate import window_grid

    r = surf.bundle.resample_s
    wg = window_grid(
        (cal.grid.n_t, r * cal.grid.n_s), surf.bundle.windows[-1], surf.bundle.overlaps[-1]
    )
    store.prepare(
        "surface",
        keys["surface"],
        n,
        {"point": wg.n_windows, "component": 3, "st": 2},
        counts=wg.counts,
        reset=force,
    )
    grid = flw.grid()
    nz, ny, nx = grid.shape
    store.prepare("volume", keys["volume"], n, {"vz": nz, "vy": ny, "vx": nx}, reset=force)
    pg = window_grid(grid.shape, flw.windows[-1], flw.overlaps[-1])
    origin, voxel = np.asarray(grid.origin, float), float(grid.voxel)
    coords = {c: origin[k] + voxel * pg.centres(2 - k) for k, c in enumerate("xyz")}
    store.prepare(
        "pair",
        keys["pair"],
        n - 1,
        {"z": pg.counts[0], "y": pg.counts[1], "x": pg.counts[2], "component": 3},
        coords=coords,
        reset=force,
    )


def run_pipeline(
    cfg: RunConfig,
    base: Path,
    config_text: str = "",
    *,
    out: str | Path | None = None,
    force: bool = False,
    quiet: bool = False,
    hook=None,
    scheduler: str | None = None,
    workers: int | None = None,
) -> dict:
    """Run every stage; returns ``{"out", "dataset", "summary", "figures", "timings", "spans"}``.

    ``scheduler``/``workers`` override the config's ``[compute]``; ``hook(stage, index)`` is the
    tests' fault injection (called in a task before its result is written)."""
    from lffsi_jax.pipeline._outputs import finished_result, recompose_and_write

    out = Path(out if out is not None else cfg.output.dir)
    scheduler = scheduler or cfg.compute.scheduler
    workers = workers or cfg.compute.workers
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
    n = len(frame_files(inp.frames))

    t = time.perf_counter()
    h_cal = stage_hash(
        "cal",
        cfg.calibration.model_dump(),
        {k: v for k, v in checksums.items() if not k.startswith("frame/")},
    )
    cal_path, cal = _calibrate(inp, cfg, out, h_cal, force, quiet)
    _span("calibrate", t)

    t = time.perf_counter()
    h_pod = stage_hash(
        "pod",
        cfg.separation.model_dump(),
        cfg.seed,
        {k: v for k, v in checksums.items() if k.startswith("frame/")},
    )
    sep = _separate(inp, cfg, out, h_pod, n, force, quiet)
    background = _background(
        sep, cfg.flow.background, stage_hash("background", h_pod, cfg.flow.background), force, quiet
    )
    _span("separate", t)

    t = time.perf_counter()
    surf, flw = surface_settings(cfg, cal), flow_settings(cfg, cal)
    keys = {
        "surface": stage_hash(
            "surface", h_cal, h_pod, cfg.seed, cfg.views.model_dump(), cfg.surface.model_dump()
        ),
        "volume": stage_hash("volume", h_cal, h_pod, cfg.views.model_dump(), cfg.flow.model_dump()),
    }
    keys["pair"] = stage_hash("pair", keys["volume"])
    store = ItemStore(out / "results.zarr")
    _prepare_store(store, cal, surf, flw, n, keys, force)
    todo = {
        "surface": np.flatnonzero(~store.done("surface")).tolist(),
        "volume": np.flatnonzero(~store.done("volume")).tolist(),
        "pair": np.flatnonzero(~store.done("pair")).tolist(),
    }
    ctx = Context(
        out,
        cal_path,
        sep / "surface.tif",
        sep / "particles.tif",
        inp.white,
        inp.dark,
        background,
        surf,
        flw,
        cfg.seed,
        stage_hash(keys),
        hook,
    )
    if any(todo.values()):
        _log(
            quiet,
            f"tasks: {len(todo['surface'])} surface frames, {len(todo['volume'])} MART volumes, "
            f"{len(todo['pair'])} PIV pairs on {scheduler!r}",
        )
    run_tasks(ctx, todo, scheduler=scheduler, workers=workers, quiet=quiet)
    _span("frames", t)

    t = time.perf_counter()
    h_out = stage_hash(
        "outputs",
        keys,
        cfg.fsi.model_dump(),
        cfg.output.model_dump(),
        cfg.surface.grid_mm,
        config_text,
        checksums,
    )
    if not force and F.is_done(
        out / "report.md", h_out
    ):  # everything is done: nothing to recompute
        result = finished_result(out)
    else:
        result = recompose_and_write(
            cfg, config_text, out, inp, store, n, checksums, flw, quiet=quiet
        )
        F.mark_done(out / "report.md", h_out)
    _span("recompose_outputs", t)
    result["timings"], result["spans"] = timings, spans
    return result
