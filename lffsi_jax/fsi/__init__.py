"""Fluid-structure recomposition: surface and flow on common coordinates, flow masked behind
the surface, surface velocity, motion envelope, time traces, dominant frequency, phase
averaging and the continuity estimate of w; ``recompose`` puts a run's surfaces and flow into
one xarray Dataset."""

from lffsi_jax.fsi._continuity import continuity_w
from lffsi_jax.fsi._dataset import (
    RecomposeSettings,
    curvature_maps,
    grid_heights,
    recompose,
    surface_grid,
)
from lffsi_jax.fsi._phase import (
    amplitude_spectrum,
    dominant_frequency,
    phase_average,
    phase_bins,
    phase_of,
)
from lffsi_jax.fsi._recompose import envelope, height_at, mask_behind, time_trace
from lffsi_jax.structure import surface_velocity

__all__ = [
    "RecomposeSettings",
    "amplitude_spectrum",
    "continuity_w",
    "curvature_maps",
    "dominant_frequency",
    "envelope",
    "grid_heights",
    "height_at",
    "mask_behind",
    "phase_average",
    "phase_bins",
    "phase_of",
    "recompose",
    "surface_grid",
    "surface_velocity",
    "time_trace",
]
