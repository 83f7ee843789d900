"""A one-time notice that JIT compilation is under way (the first call of a stage with new
shapes takes seconds to minutes; later calls reuse the compiled kernels). Printed to stderr
once per process and key; ``LFFSI_QUIET=1`` silences it."""

from __future__ import annotations

import os
import sys

_SEEN: set = set()


def compiling(stage: str, key) -> None:
    """Say, once per ``(stage, key)`` in this process, that ``stage`` compiles for new shapes."""
    if (stage, key) in _SEEN:
        return
    _SEEN.add((stage, key))
    if not os.environ.get("LFFSI_QUIET"):
        print(
            f"[lffsi_jax] {stage}: compiling for {key} (first call only; later calls reuse it)",
            file=sys.stderr,
            flush=True,
        )
