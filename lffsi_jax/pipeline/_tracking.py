"""The ``[tracking]`` stage of ``lffsi run``: particle tracks through the separated particle
frames (``track.reconstruct_tracks``, the driver of ``lffsi track``) after the flow, written
to ``RUN/tracks.nc`` and ``RUN/tracks.vtp``; skipped when done with the same stage hash."""

from __future__ import annotations

from pathlib import Path

from lffsi_jax.pipeline import _files as F
from lffsi_jax.pipeline._config import RunConfig, locate_settings, track_settings


def track_stage(cfg: RunConfig, ctx, cal, store, n: int, key: str, force: bool, log) -> Path:
    """Tracks of the run's particle frames (``ctx``: the per-frame tasks' context, whose
    background is removed from each raw frame first, as for MART), new particles sought in the
    MART volumes the run stored; returns ``tracks.nc``."""
    from lffsi_jax.io.tracks import write_tracks
    from lffsi_jax.pipeline._outputs import flow_of
    from lffsi_jax.pipeline._tasks import particle_views
    from lffsi_jax.track import TrackingSettings, reconstruct_tracks

    path = Path(ctx.out) / "tracks.nc"
    if not force and F.is_done(path, key):
        return path
    log("tracking particles (PTV)")
    flw = ctx.flow
    settings = TrackingSettings(flw, locate_settings(cfg), track_settings(cfg), cfg.tracking.shake)
    series = flow_of(store, n, flw) if cfg.tracking.predictor == "piv" else None
    res = reconstruct_tracks(
        lambda k: particle_views(ctx, k),
        n,
        flw.uv,
        cal,
        settings,
        flow=series,
        volumes_of=lambda k: store.read("volume", k)["intensity"],  # the run's MART volumes
        name=str(ctx.particle_stack),
    )
    write_tracks(ctx.out, res.tracks, res.bins, vtk=cfg.output.vtk, attrs=res.statistics)
    F.mark_done(path, key)
    return path
