"""Particle tracking (PTV): 3D particle detection in MART volumes, position refinement by
analysis-by-synthesis through the calibrated lines of sight, ghost culling by support across
views (``detect_particles``, ``refine_particles``, ``locate_particles``); tracks over time
(``link_tracks``, ``Tracks``), Eulerian bins of their velocities (``bin_tracks``) and the stage
driver (``tracking_settings``, ``reconstruct_tracks``)."""

from lffsi_jax.track._bin import TrackBins, bin_edges, bin_tracks
from lffsi_jax.track._bin_guide import GUIDES
from lffsi_jax.track._detect import detect_particles
from lffsi_jax.track._driver import (
    TrackingSettings,
    TrackResult,
    piv_axes,
    reconstruct_tracks,
    tracking_settings,
)
from lffsi_jax.track._fit import ParticleFit, refine_particles
from lffsi_jax.track._link import Linker, TrackSettings, assign, field_predictor, link_tracks
from lffsi_jax.track._locate import locate_particles
from lffsi_jax.track._settings import COVARIANCES, LocateSettings
from lffsi_jax.track._tracks import Tracks
from lffsi_jax.track._velocity import extrapolate, local_fit, poly_fit

__all__ = [
    "COVARIANCES",
    "GUIDES",
    "Linker",
    "LocateSettings",
    "ParticleFit",
    "TrackBins",
    "TrackResult",
    "TrackSettings",
    "TrackingSettings",
    "Tracks",
    "assign",
    "bin_edges",
    "bin_tracks",
    "detect_particles",
    "extrapolate",
    "field_predictor",
    "link_tracks",
    "local_fit",
    "locate_particles",
    "piv_axes",
    "poly_fit",
    "reconstruct_tracks",
    "refine_particles",
    "tracking_settings",
]
