"""The ``[tracking]`` stage of ``lffsi run``: particle tracks through the separated particle
frames (``track.reconstruct_tracks``, the driver of ``lffsi track``) after the flow, written
to ``RUN/tracks.nc`` and ``RUN/tracks.vtp``; skipped when done with the same stage hash."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lffsi_jax.pipeline import _files as F
from lffsi_jax.pipeline._config import RunConfig, track_settings


def track_stage(cfg: RunConfig, ctx, cal, store, n: int, key: str, force: bool, log) -> Path:
    """Tracks of the run's particle frames (``ctx``: the per-frame tasks' context, whose
    background is removed from each raw frame first, as for MART); returns ``tracks.nc``."""
    from lffsi_jax.flow import raw_views
    from lffsi_jax.io.stacks import open_stack
    from lffsi_jax.io.tiff import read_tiff
    from lffsi_jax.io.tracks import write_tracks
    from lffsi_jax.pipeline._outputs import flow_of
    from lffsi_jax.track import reconstruct_tracks, tracking_settings

    path = Path(ctx.out) / "tracks.nc"
    if not force and F.is_done(path, key):
        return path
    log("tracking particles (PTV)")
    flw = ctx.flow
    bg = 0.0 if ctx.background is None else read_tiff(ctx.background).astype(np.float32)
    white = None if ctx.white is None else read_tiff(ctx.white).astype(np.float32)
    stack = open_stack(ctx.particle_stack)

    def views_of(k):
        frame = np.asarray(stack.read_frames(k, k + 1)[0], np.float32) - bg
        return raw_views(frame, cal, flw, white=white)

    settings = tracking_settings(
        cal,
        raw=True,
        link=track_settings(cfg),
        **{f: getattr(flw, f) for f in flw.__dataclass_fields__},
    )
    series = flow_of(store, n, flw) if cfg.tracking.predictor == "piv" else None
    try:
        res = reconstruct_tracks(
            views_of, n, flw.uv, cal, settings, flow=series, name=str(ctx.particle_stack)
        )
    finally:
        stack.close()
    write_tracks(ctx.out, res.tracks, res.bins, vtk=cfg.output.vtk, attrs=res.statistics)
    F.mark_done(path, key)
    return path
