"""``separate_stack``: the one road from frames to surface and particle stacks (``lffsi separate``,
``lffsi run``, notebooks), streamed over pixel blocks so memory is bounded by a block (plus, with
``algorithm="robust"``, the robust chain's per-pixel medians: one float per pixel and mode set).

Passes over the stack (each reads every block once): the input's POD (snapshots 1, rSVD
``q + 2``); with ``algorithm="robust"`` one more POD per ``iterations`` (of the particle-free
frames, ``separate._robust``); ``renormalise`` 1; the separation 1. With ``out_dir`` the stacks are
written block by block to temporary files renamed into place only when every pass has succeeded;
without it they are returned as arrays.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.io.stacks import Stack, StackWriter, open_stack
from lffsi_jax.separate._result import POD
from lffsi_jax.separate._robust import clean_block, robust_split_block
from lffsi_jax.separate._select import select_modes
from lffsi_jax.separate._separate import renormalise_scale, split_block
from lffsi_jax.separate._settings import SeparateSettings
from lffsi_jax.separate._stream import _check_stack, _Passes, _pod_passes, _resolve, auto_block_size

NAMES = ("surface.tif", "particles.tif")


@dataclasses.dataclass(frozen=True)
class Separation:
    """What :func:`separate_stack` did.

    ``pod``: the input's POD (its spectrum chose ``k``); ``pod_clean``: the POD of the last
    particle-free frames (robust) or ``pod`` again (plain). ``surface``/``particles``: the written
    paths, or ``(n, H, W)`` arrays when no ``out_dir`` was given. ``particle_scale``: the
    ``renormalise`` factor (1 without). ``seconds``: wall time of all passes.
    """

    pod: POD
    k: int
    rule: str | None
    surface: Path | NumArray
    particles: Path | NumArray
    block_size: int
    particle_scale: float
    settings: SeparateSettings
    pod_clean: POD
    seconds: float


def _to_dtype(a: NumArray, dtype: np.dtype) -> np.ndarray:
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return np.clip(np.rint(a), max(info.min, 0), info.max).astype(dtype)
    return a.astype(dtype)


class _ArrayOut:
    """In-memory stand-in for :class:`StackWriter` (``out_dir=None``)."""

    def __init__(self, shape, dtype):
        self.a = np.empty((shape[0], int(np.prod(shape[1:]))), dtype)
        self.shape = shape

    def write_pixels(self, p0, block):
        self.a[:, p0 : p0 + block.shape[1]] = block

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _writers(out_dir, shape, dtype, names):
    if out_dir is None:
        return _ArrayOut(shape, dtype), _ArrayOut(shape, dtype)
    return StackWriter(out_dir / names[0], shape, dtype), StackWriter(
        out_dir / names[1], shape, dtype
    )


def separate_stack(
    stack: Stack | str | Path | NumArray,
    settings: SeparateSettings | None = None,
    out_dir: str | Path | None = None,
    *,
    key: jax.Array | None = None,
    names: tuple[str, str] = NAMES,
    progress: bool = True,
) -> Separation:
    """Separate frames ``(n_frames, H, W)`` (a path, a :class:`Stack` or an array) into surface
    and particle stacks by ``settings`` (:class:`SeparateSettings`; None: the defaults).

    Writes ``out_dir/surface.tif`` and ``particles.tif`` (``names``) when ``out_dir`` is given,
    else returns the arrays. ``key``: the rSVD PRNG key (default ``jax.random.key(settings.seed)``).
    Errors (one frame, NaN/inf or all-zero frames, ``k ≥ n_frames``) are raised before anything
    is written; they name the input.
    """
    settings = SeparateSettings() if settings is None else settings
    if not isinstance(settings, SeparateSettings):
        raise ValueError(f"settings: expected a SeparateSettings, got {type(settings).__name__}")
    t0 = time.perf_counter()
    stack = stack if isinstance(stack, Stack) else open_stack(stack)
    s = settings
    key = jax.random.key(s.seed) if key is None else key
    k_fixed = None if s.modes == "auto" else int(s.modes)
    _check_stack(stack, k_fixed)
    method, rank = _resolve(stack, s.method, k_fixed, key, s.oversample, s.power_iters)
    if method == "snapshots":
        rank = None  # the full spectrum: one pass costs the same and the report plots it
    bs = s.block_size or auto_block_size(stack.n_frames, stack.n_pixels)
    per_pod = 1 if method == "snapshots" else s.power_iters + 2
    iters = s.iterations if s.algorithm == "robust" else 0
    n_passes = per_pod * (1 + iters) + 1 + int(s.renormalise)
    passes = _Passes(stack, bs, n_passes, progress)
    out_dir = None if out_dir is None else Path(out_dir)
    try:
        pod = _pod_passes(stack, passes, method, rank, key, s.oversample, s.power_iters)
        k = select_modes(pod, s.rule) if k_fixed is None else k_fixed
        us, pod_clean = [jnp.asarray(pod.temporal[:, :k])], pod
        medians: dict[int, list] = {}  # the robust chain's medians by block start, kept
        for j in range(iters):
            prev = jnp.stack(us)
            pod_clean = _pod_passes(
                stack,
                passes,
                method,
                None if rank is None else k,
                jax.random.fold_in(key, j + 1),
                s.oversample,
                s.power_iters,
                lambda p0, xb, prev=prev: clean_block(xb, prev, medians.setdefault(p0, [])),
                False,
            )
            us.append(jnp.asarray(pod_clean.temporal[:, :k]))
        modes = jnp.stack(us)
        thr = float(s.threshold)

        def split(p0, xb):
            if s.algorithm == "pod":
                return split_block(xb, modes[0])
            return robust_split_block(xb, modes, thr, medians.setdefault(p0, []))

        scale = 1.0
        if s.renormalise:
            x_max = p_max = 0.0
            for p0, _, xb in passes.run("particle range"):
                _, pb = split(p0, xb)
                x_max, p_max = max(x_max, float(np.max(xb))), max(p_max, float(jnp.max(pb)))
            scale = float(renormalise_scale(x_max, p_max))
        dtype = stack.dtype if s.out_dtype == "same" else np.dtype(s.out_dtype)
        ws, wp = _writers(out_dir, stack.shape, dtype, names)
        with ws, wp:
            for p0, _, xb in passes.run("separation"):
                sb, pb = split(p0, xb)
                ws.write_pixels(p0, _to_dtype(np.asarray(sb), dtype))
                wp.write_pixels(p0, _to_dtype(np.asarray(pb) * scale, dtype))
    finally:
        passes.close()
    if out_dir is None:
        surface, particles = ws.a.reshape(stack.shape), wp.a.reshape(stack.shape)
    else:
        surface, particles = out_dir / names[0], out_dir / names[1]
    return Separation(
        pod,
        k,
        None if k_fixed else s.rule,
        surface,
        particles,
        bs,
        scale,
        s,
        pod_clean,
        time.perf_counter() - t0,
    )


def separate_stream(
    stack: Stack | str | Path,
    out_dir: str | Path,
    *,
    modes: int | str = "auto",
    rule: str = "knee",
    method: str = "auto",
    key: jax.Array | None = None,
    oversample: int = 5,
    power_iters: int = 1,
    block_size: int | None = None,
    out_dtype: str = "same",
    renormalise: bool = False,
    algorithm: str = "pod",
    names: tuple[str, str] = NAMES,
    progress: bool = True,
) -> Separation:
    """Plain-POD keyword form of :func:`separate_stack` (``algorithm="pod"`` by default), writing
    to ``out_dir``."""
    settings = SeparateSettings(
        modes=modes,
        rule=rule,
        algorithm=algorithm,
        method=method,
        oversample=oversample,
        power_iters=power_iters,
        block_size=block_size,
        out_dtype=out_dtype,
        renormalise=renormalise,
    )
    return separate_stack(stack, settings, out_dir, key=key, names=names, progress=progress)
