"""POD methods and the choice between them by cost (shared by the in-memory and streamed
entry points)."""

from __future__ import annotations

METHODS = ("auto", "snapshots", "rsvd")
DEFAULT_MAX_MODES = 40  # modes computed by rSVD when the mode count is chosen automatically


def choose_method(
    n_frames: int, rank: int | None, *, oversample: int = 10, power_iters: int = 2
) -> str:
    """``"snapshots"`` or ``"rsvd"``, whichever makes fewer FLOPs.

    Snapshots: ``2 n² p`` (one pass; all ``n`` modes). rSVD: ``(4(q+1) + 2)·n·p·l`` with
    ``l = rank + oversample`` (``q + 2`` passes; top ``rank`` modes). Snapshots wins for
    ``n ≤ (2q + 3)·l``, i.e. short sequences. ``rank=None`` (mode count chosen later) is costed
    as ``DEFAULT_MAX_MODES`` modes.
    """
    rank = min(DEFAULT_MAX_MODES, n_frames - 1) if rank is None else rank
    width = min(rank + oversample, n_frames)
    if width >= n_frames:
        return "snapshots"
    return "snapshots" if n_frames <= (2 * power_iters + 3) * width else "rsvd"
