"""Fold a function over fixed-size pixel (column) blocks of a snapshot matrix, inside jit."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float


def check_matrix(x, name: str = "X") -> None:
    """Shape check at trace time: ``x`` must be ``(n_frames, n_pixels)`` floating, ≥ 2 frames."""
    if x.ndim != 2:
        raise ValueError(
            f"{name}: expected a (n_frames, n_pixels) matrix, got shape {x.shape}; "
            "reshape a stack with x.reshape(n_frames, -1)"
        )
    if x.shape[0] < 2:
        raise ValueError(f"{name}: POD needs at least 2 frames, got {x.shape[0]}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(
            f"{name}: expected a floating dtype, got {x.dtype}; cast with x.astype(float32)"
        )


def fold_blocks(fn: Callable, init, x: Float[ArrayLike, "n p"], block_size: int | None):
    """``carry = fn(carry, x[:, p0:p1])`` over consecutive column blocks of ``block_size``.

    ``block_size=None`` (or ≥ n_pixels) is one call on the whole matrix. Full blocks run in a
    ``lax.fori_loop`` (one compiled body); a shorter last block is one more static call.
    """
    p = x.shape[1]
    if block_size is None or block_size >= p:
        return fn(init, x)
    if block_size < 1:
        raise ValueError(f"block_size must be a positive int or None, got {block_size}")
    nfull, rest = divmod(p, block_size)

    def body(i, carry):
        xb = jax.lax.dynamic_slice_in_dim(x, i * block_size, block_size, axis=1)
        return fn(carry, xb)

    carry = jax.lax.fori_loop(0, nfull, body, init)
    if rest:
        carry = fn(carry, x[:, nfull * block_size :])
    return carry


def kahan_add(acc: tuple[Array, Array], y: Array) -> tuple[Array, Array]:
    """Compensated (Kahan) summation step: ``(sum, compensation) + y``."""
    s, c = acc
    y = y - c
    t = s + y
    return t, (t - s) - y
