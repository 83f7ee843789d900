"""The static background of the separated particle frames, per pixel over time, in one streamed
pass (pixel blocks × all frames, memory bounded by a block).

POD leaves part of the structure in the particle images of a short sequence (a speckled plate
moving in depth is not a few modes). That leftover is nearly static, so MART reconstructs it
as ghosts that are the same in every frame, and 3D PIV then reads zero motion: on a 16-frame
48×36-lenslet case u read 0.009 mm/frame for a true 0.42; after subtracting the per-pixel
temporal median of the particle frames 0.409 (``benchmarks/RESULTS.md``). The median is taken
in the raw-image domain, before decoding, which is linear, so it stays one streamed pass.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lffsi_jax.io.stacks import Stack
from lffsi_jax.io.tiff import write_tiff

MODES = ("none", "min", "median")


def static_background(
    stack: Stack, mode: str, out: Path, block_bytes: int = 32 << 20
) -> Path | None:
    """Per-pixel ``"median"`` or ``"min"`` of ``stack`` over its frames, written to ``out``
    (one float32 frame); None for ``"none"``."""
    if mode not in MODES:
        raise ValueError(f"flow.background must be one of {MODES}, got {mode!r}")
    if mode == "none":
        return None
    if mode == "median" and stack.n_frames < 3:
        raise ValueError(
            f"flow.background = 'median' needs at least 3 frames, got {stack.n_frames}; use 'none'"
        )
    reduce = np.median if mode == "median" else np.min
    block = max(256, block_bytes // (4 * stack.n_frames))
    bg = np.empty(stack.n_pixels, np.float32)
    for p0 in range(0, stack.n_pixels, block):
        p1 = min(p0 + block, stack.n_pixels)
        bg[p0:p1] = reduce(np.asarray(stack.read_pixels(p0, p1), np.float32), axis=0)
    write_tiff(out, bg.reshape(stack.frame_shape))
    return Path(out)
