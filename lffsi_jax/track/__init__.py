"""Particle tracking (PTV): tracks over time, Eulerian bins of their velocities and the stage
driver (the LINK half; the one-frame particle fit lives beside it)."""

from lffsi_jax.track._bin import TrackBins, bin_edges, bin_tracks
from lffsi_jax.track._driver import (
    TrackingSettings,
    TrackResult,
    piv_axes,
    reconstruct_tracks,
    tracking_settings,
)
from lffsi_jax.track._link import Linker, TrackSettings, assign, field_predictor, link_tracks
from lffsi_jax.track._tracks import Tracks
from lffsi_jax.track._velocity import extrapolate, local_fit, poly_fit

__all__ = [
    "Linker",
    "TrackBins",
    "TrackResult",
    "TrackSettings",
    "TrackingSettings",
    "Tracks",
    "assign",
    "bin_edges",
    "bin_tracks",
    "extrapolate",
    "field_predictor",
    "link_tracks",
    "local_fit",
    "piv_axes",
    "poly_fit",
    "reconstruct_tracks",
    "tracking_settings",
]
