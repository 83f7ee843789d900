"""Out-of-core POD of a stack on disk, in pixel blocks (the passes :func:`separate_stack` uses).

Every pass reads the stack as blocks of ``block_size`` flat pixels × all frames
(:meth:`lffsi_jax.io.stacks.Stack.read_pixels`), so the peak memory is a few blocks, whatever the
number of pixels. A POD takes 1 pass (snapshots: correlation) or ``q + 2`` (rSVD).
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from lffsi_jax._types import NumArray
from lffsi_jax.io.stacks import Stack, open_stack
from lffsi_jax.separate._methods import DEFAULT_MAX_MODES, METHODS, choose_method
from lffsi_jax.separate._result import POD
from lffsi_jax.separate._rsvd import (
    krylov_pod,
    power_init,
    power_update,
    project_init,
    project_update,
    sketch_width,
)
from lffsi_jax.separate._snapshots import gram_init, gram_matrix, gram_update, pod_from_gram

BLOCK_BYTES = 32 * 2**20  # default float32 bytes of one (n_frames × block) block


def auto_block_size(n_frames: int, n_pixels: int, block_bytes: int = BLOCK_BYTES) -> int:
    """Pixels per block so that one float32 block is about ``block_bytes`` (≥ 256 pixels)."""
    return int(min(n_pixels, max(256, block_bytes // (4 * n_frames))))


def _blocks(n_pixels: int, block_size: int) -> list[tuple[int, int]]:
    return [(p, min(p + block_size, n_pixels)) for p in range(0, n_pixels, block_size)]


class _Passes:
    """One tqdm bar over all block reads of all passes."""

    def __init__(self, stack: Stack, block_size: int, n_passes: int, progress: bool):
        self.stack, self.blocks = stack, _blocks(stack.n_pixels, block_size)
        self.n_passes, self.done = n_passes, 0
        self.bar = tqdm(
            total=n_passes * len(self.blocks),
            disable=not progress,
            unit="block",
            desc=f"{Path(stack.name).name}",
        )

    def run(self, label: str):
        self.done += 1
        self.bar.set_description(f"pass {self.done}/{self.n_passes} {label}")
        for p0, p1 in self.blocks:
            yield p0, p1, self.stack.read_pixels(p0, p1)
            self.bar.update(1)

    def close(self):
        self.bar.close()


def _check_stack(stack: Stack, rank: int | None) -> None:
    n = stack.n_frames
    if n < 2:
        raise ValueError(f"{stack.name}: POD needs at least 2 frames, got {n}")
    if rank is not None and not 1 <= rank < n:
        raise ValueError(
            f"{stack.name}: {rank} modes requested but the stack has only {n} frames "
            f"(at most {n - 1} surface modes, so that particles remain)"
        )


def frame_energy_check(name: str, energy: NumArray) -> None:
    """Raise, naming ``name``, for frames whose energy ``Σ x²`` ``(n_frames,)`` is NaN/inf (a NaN
    or inf value) or 0 (an all-zero frame)."""
    bad = np.flatnonzero(~np.isfinite(energy))
    if bad.size:
        raise ValueError(f"{name}: frames {bad[:10].tolist()} hold NaN or inf values")
    zero = np.flatnonzero(energy == 0)
    if zero.size:
        raise ValueError(
            f"{name}: frames {zero[:10].tolist()} are all zero (no signal to decompose)"
        )


def _step(update, acc, *args):
    """``update(acc, *args)`` after the previous update has finished: JAX dispatches
    asynchronously, so without this wait the host runs ahead and every block of a pass sits in
    memory at once (measured: 1.7 GB over 0.5 GB of data); now at most two blocks do."""
    new = update(acc, *args)
    jax.block_until_ready(acc)
    return new


def _pod_passes(
    stack, passes, method, rank, key, oversample, power_iters, transform=None, check=True
) -> POD:
    """POD of the stack's blocks (of ``transform(p0, block)`` when given, ``p0`` the block's first
    pixel) in 1 or ``q + 2`` passes; with ``check`` the first pass also checks the frames
    (NaN/inf, all-zero)."""
    n = stack.n_frames
    energy = np.zeros(n, np.float64)
    tf = transform or (lambda p0, xb: xb)

    def first(p0, xb):  # value checks ride on the first pass (NaN/inf and all-zero frames)
        xf = np.asarray(xb, np.float32)
        if check:
            energy[:] += np.einsum("ij,ij->i", xf, xf, dtype=np.float64)
        return tf(p0, xf)

    def done_first():
        if check:
            frame_energy_check(stack.name, energy)

    tag = "" if transform is None else " (cleaned)"
    if method == "snapshots":
        acc = gram_init(n)
        for p0, _, xb in passes.run("correlation" + tag):
            acc = _step(gram_update, acc, first(p0, xb))
        done_first()
        return pod_from_gram(gram_matrix(acc), stack.n_pixels, rank)
    width = sketch_width(rank, oversample, n)

    def power_pass(it, q):
        acc = power_init(n, width)
        for p0, _, xb in passes.run(f"power {it + 1}" + tag):
            acc = _step(power_update, acc, first(p0, xb) if it == 0 else tf(p0, xb), q)
        if it == 0:
            done_first()
        return acc

    def project_pass(k, u):
        acc = project_init(k.shape[1])
        for p0, _, xb in passes.run("ritz" + tag):
            acc = _step(project_update, acc, tf(p0, xb), k, u)
        return acc

    return krylov_pod(power_pass, project_pass, key, n, width, power_iters, stack.n_pixels, rank)


def _resolve(stack: Stack, method: str, rank: int | None, key, oversample: int, power_iters: int):
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "auto":
        method = choose_method(stack.n_frames, rank, oversample=oversample, power_iters=power_iters)
    if method == "rsvd":
        rank = min(DEFAULT_MAX_MODES, stack.n_frames - 1) if rank is None else rank
        if key is None:
            raise ValueError("method='rsvd' needs an explicit PRNG key, e.g. key=jax.random.key(0)")
    return method, rank


def pod_stream(
    stack: Stack | str | Path,
    *,
    rank: int | None = None,
    method: str = "auto",
    key: jax.Array | None = None,
    oversample: int = 5,
    power_iters: int = 1,
    block_size: int | None = None,
    progress: bool = True,
) -> POD:
    """POD of a stack on disk (path or :class:`Stack`) in pixel blocks; see
    :func:`separate_stream`."""
    stack = stack if isinstance(stack, Stack) else open_stack(stack)
    _check_stack(stack, rank)
    method, rank = _resolve(stack, method, rank, key, oversample, power_iters)
    bs = block_size or auto_block_size(stack.n_frames, stack.n_pixels)
    passes = _Passes(stack, bs, 1 if method == "snapshots" else power_iters + 2, progress)
    try:
        return _pod_passes(stack, passes, method, rank, key, oversample, power_iters)
    finally:
        passes.close()
