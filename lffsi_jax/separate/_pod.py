"""In-memory POD entry point: choose the method by cost, validate the input, dispatch."""

from __future__ import annotations

import jax
import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.io.stacks import ArrayStack
from lffsi_jax.separate._methods import DEFAULT_MAX_MODES, METHODS, choose_method
from lffsi_jax.separate._result import POD
from lffsi_jax.separate._rsvd import rsvd
from lffsi_jax.separate._snapshots import snapshots
from lffsi_jax.separate._stream import frame_energy_check, pod_stream

HOST_STREAM_BYTES = 256 * 2**20  # NumPy stacks whose float32 copy is larger stream in blocks
_ALIAS_ALIGN = 64  # bytes: JAX's CPU client uses such a host buffer in place (measured)


@jax.jit
def _frame_energy(flat):
    return jax.numpy.sum(flat * flat, axis=1)


def _aliased(x) -> bool:
    """True where ``jax.device_put(x)`` uses the NumPy buffer in place, with no copy: a float32,
    C-contiguous, 64-byte-aligned array on a CPU backend (an ``.npy`` memory map, or a buffer
    allocated so; plain large NumPy arrays are usually 16-byte aligned and are copied)."""
    return (
        isinstance(x, np.ndarray)
        and x.dtype == np.float32
        and x.flags.c_contiguous
        and x.ctypes.data % _ALIAS_ALIGN == 0
        and jax.default_backend() == "cpu"
    )


def check_frames(x: NumArray, name: str = "stack") -> None:
    """Value checks at the boundary: ≥ 2 frames, finite, no all-zero frame; errors name ``name``."""
    if x.ndim < 2:
        raise ValueError(f"{name}: expected (n_frames, ...) frames, got shape {x.shape}")
    if x.shape[0] < 2:
        raise ValueError(f"{name}: POD needs at least 2 frames, got {x.shape[0]}")
    flat = x.reshape(x.shape[0], -1)
    if np.issubdtype(flat.dtype, np.floating):
        bad = np.flatnonzero(~np.isfinite(flat).all(axis=1))
        if bad.size:
            raise ValueError(f"{name}: frames {bad[:10].tolist()} hold NaN or inf values")
    zero = np.flatnonzero(~flat.any(axis=1))
    if zero.size:
        raise ValueError(
            f"{name}: frames {zero[:10].tolist()} are all zero (no signal to decompose)"
        )


def pod(
    x,
    *,
    rank: int | None = None,
    method: str = "auto",
    key: jax.Array | None = None,
    oversample: int = 5,
    power_iters: int = 1,
    block_size: int | None = 8192,
    check: bool = True,
) -> POD:
    """POD of frames ``x`` ``(n_frames, ...)`` (raw frames, perspective-view stacks: any trailing
    shape is flattened to pixels). ``rank=None``: all modes with snapshots, ``DEFAULT_MAX_MODES``
    with rSVD. ``method="auto"`` picks by FLOPs (:func:`choose_method`); ``rsvd`` needs ``key``.

    A NumPy (or memory-mapped) stack is not copied to the device: on a CPU, an aligned float32
    array (:func:`_aliased`) is used in place; otherwise one whose float32 copy exceeds
    ``HOST_STREAM_BYTES`` is read by the same passes in pixel blocks (:func:`pod_stream`), so
    the memory held is a few blocks (``rank`` < n_frames there)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    n = x.shape[0] if x.ndim else 0
    in_place = x.ndim >= 2 and _aliased(x)
    big = isinstance(x, np.ndarray) and x.ndim >= 2 and 4 * x.size > HOST_STREAM_BYTES
    if big and not in_place and (rank or 0) < n:
        stack = ArrayStack(x.reshape(n, 1, -1), name="stack")
        return pod_stream(
            stack,
            rank=rank,
            method=method,
            key=key,
            oversample=oversample,
            power_iters=power_iters,
            progress=False,
        )
    if check and not in_place:
        check_frames(np.asarray(x))
    if rank is not None and not 1 <= rank <= n:
        raise ValueError(f"rank={rank} modes requested but the stack has only {n} frames")
    if in_place:
        flat = jax.device_put(x.reshape(n, -1))
        if check:  # one fused read, no temporary of the data's size
            frame_energy_check("stack", np.asarray(_frame_energy(flat)))
    else:
        flat = jax.numpy.asarray(x, jax.numpy.float32).reshape(n, -1)
    if method == "auto":
        method = choose_method(n, rank, oversample=oversample, power_iters=power_iters)
    if method == "snapshots":
        return snapshots(flat, rank=rank, block_size=block_size)
    if rank is None:
        rank = min(DEFAULT_MAX_MODES, n)
    if key is None:
        raise ValueError("method='rsvd' needs an explicit PRNG key, e.g. key=jax.random.key(0)")
    return rsvd(
        flat, rank, key, oversample=oversample, power_iters=power_iters, block_size=block_size
    )
