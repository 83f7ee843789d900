"""POD methods and the choice between them by cost (shared by the in-memory and streamed
entry points)."""

from __future__ import annotations

METHODS = ("auto", "snapshots", "rsvd")
DEFAULT_MAX_MODES = 40  # modes computed by rSVD when the mode count is chosen automatically


def choose_method(
    n_frames: int, rank: int | None, *, oversample: int = 5, power_iters: int = 1
) -> str:
    """``"snapshots"`` or ``"rsvd"``, whichever makes fewer FLOPs.

    Snapshots: ``2 n² p`` (one pass; all ``n`` modes). rSVD (block Krylov): ``q + 1`` power
    passes of ``4 n p l`` and a last pass of ``2 n p (q+2) l`` with ``l = rank + oversample``
    (``q + 2`` passes; top ``rank`` modes), ``(6q + 8)·n·p·l`` in all. Snapshots wins for
    ``n ≤ (3q + 4)·l``, i.e. short sequences. ``rank=None`` (mode count chosen later) is costed
    as ``DEFAULT_MAX_MODES`` modes.
    """
    rank = min(DEFAULT_MAX_MODES, n_frames - 1) if rank is None else rank
    width = min(rank + oversample, n_frames)
    if width >= n_frames:
        return "snapshots"
    return "snapshots" if n_frames <= (3 * power_iters + 4) * width else "rsvd"
