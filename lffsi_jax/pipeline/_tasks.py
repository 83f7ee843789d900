"""The per-item tasks of ``lffsi run``: one frame's surface, one frame's MART volume, one frame
pair's 3D PIV. Each reads its inputs from the run folder, calls the stage's library driver (the
same functions ``lffsi surface`` / ``lffsi flow`` call) and writes its region of the run's
:class:`~lffsi_jax.pipeline._store.ItemStore`. Tasks are plain picklable calls, so the serial
path and Dask workers run the same code; what is costly to set up (the calibration, the
factored MART geometry, the jitted kernels) is built once per process and reused.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from lffsi_jax.pipeline._store import ItemStore

_CACHE: dict = {}  # per process: (what, key) → object


@dataclasses.dataclass(frozen=True)
class Context:
    """Everything a task needs (picklable; ``key`` names the stage hashes, the cache key).

    ``hook``: fault injection for tests, ``hook(stage, index)`` called before a result is
    written (a raise or a killed process there loses only that item)."""

    out: Path
    calibration: Path
    surface_stack: Path
    particle_stack: Path
    white: Path | None
    dark: Path | None
    background: Path | None  # static background of the particle frames (``_background``), or None
    surface: object  # structure.SurfaceSettings
    flow: object  # flow.FlowSettings
    seed: int
    key: str
    hook: object = None

    @property
    def store(self) -> ItemStore:
        return ItemStore(self.out / "results.zarr")


def _cached(what: str, ctx: Context, make):
    k = (what, ctx.key, str(ctx.out))
    if k not in _CACHE:
        _CACHE[k] = make()
    return _CACHE[k]


def _cal(ctx: Context):
    from lffsi_jax.calib import load_calibration

    return _cached("calibration", ctx, lambda: load_calibration(ctx.calibration))


def _image(ctx: Context, which: str):
    from lffsi_jax.io.tiff import read_tiff

    path = getattr(ctx, which)
    return None if path is None else _cached(which, ctx, lambda: read_tiff(path).astype(np.float32))


def _frame(path: Path, k: int) -> np.ndarray:
    from lffsi_jax.io.stacks import open_stack

    with open_stack(path) as st:
        return np.asarray(st.read_frames(k, k + 1)[0], np.float32)


def particle_views(ctx: Context, k: int):
    """Perspective views (K, T, S) of frame ``k`` of the separated particle stack, its static
    background removed and devignetted by the white (what MART and the tracking see)."""
    from lffsi_jax.flow import raw_views

    frame = _frame(ctx.particle_stack, k)
    if ctx.background is not None:
        frame = frame - _image(ctx, "background")
    return raw_views(frame, _cal(ctx), ctx.flow, white=_image(ctx, "white"))


def _fault(ctx: Context, stage: str, k: int) -> None:
    if ctx.hook is not None:
        ctx.hook(stage, k)
    n = os.environ.get("LFFSI_FAIL_AFTER")
    if n is not None:
        _CACHE["faults"] = _CACHE.get("faults", 0) + 1
        if _CACHE["faults"] > int(n):
            raise RuntimeError(f"LFFSI_FAIL_AFTER={n}: injected failure at {stage} {k}")


def surface_task(ctx: Context, k: int) -> int:
    """Point cloud of frame ``k`` of the separated surface stack
    (``structure.reconstruct_frame``)."""
    from lffsi_jax.structure import frame_key, reconstruct_frame

    pc = reconstruct_frame(
        _frame(ctx.surface_stack, k),
        _cal(ctx),
        ctx.surface,
        frame_key(ctx.seed, k),
        dark=_image(ctx, "dark"),
        white=_image(ctx, "white"),
        name=f"{ctx.surface_stack} (frame {k})",
    )
    arrays = {
        f: np.asarray(getattr(pc, f))
        for f in (
            "xyz",
            "residual",
            "confidence",
            "sigma",
            "valid",
            "st",
            "slope",
            "inlier_fraction",
        )
    }
    _fault(ctx, "surface", k)
    ctx.store.write("surface", k, arrays)
    return int(arrays["valid"].sum())


def geometry(ctx: Context):
    """(volume grid, factored MART geometry) of the run's calibration, once per process."""
    from lffsi_jax.flow import flow_geometry

    def make():
        cal = _cal(ctx)
        shape = (cal.grid.n_t, (2 if cal.grid.kind == "hexagonal" else 1) * cal.grid.n_s)
        grid, geom, _ = flow_geometry(cal, ctx.flow, ctx.flow.uv, shape)
        return grid, geom

    return _cached("geometry", ctx, make)


def volume_task(ctx: Context, k: int) -> int:
    """MART volume of frame ``k`` of the separated particle stack (``flow.reconstruct_volume``)."""
    from lffsi_jax.flow import reconstruct_volume

    _, geom = geometry(ctx)
    views = particle_views(ctx, k)
    vol = reconstruct_volume(views, geom, ctx.flow, name=f"{ctx.particle_stack} (frame {k})")
    _fault(ctx, "volume", k)
    ctx.store.write("volume", k, {"intensity": np.asarray(vol)})
    return k


def pair_task(ctx: Context, k: int, *_after) -> int:
    """3D PIV of the volumes of frames ``k`` and ``k + 1`` (``flow.pair_field``); ``_after``:
    the futures of those volumes' tasks (Dask waits for them)."""
    from lffsi_jax.flow import pair_field

    grid, _ = geometry(ctx)
    store = ctx.store
    va, vb = (store.read("volume", j)["intensity"] for j in (k, k + 1))
    f = pair_field(va, vb, grid, ctx.flow)
    _fault(ctx, "pair", k)
    store.write(
        "pair",
        k,
        {
            "velocity": np.asarray(f.velocity),
            "snr": np.asarray(f.snr),
            "valid": np.asarray(f.valid),
        },
    )
    return k
