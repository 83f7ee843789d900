"""Particle tracking (PTV): 3D particle detection in MART volumes, position refinement by
analysis-by-synthesis through the calibrated lines of sight, ghost culling by support across
views (``detect_particles``, ``refine_particles``, ``locate_particles``)."""

from lffsi_jax.track._detect import detect_particles
from lffsi_jax.track._fit import ParticleFit, refine_particles
from lffsi_jax.track._locate import locate_particles
from lffsi_jax.track._settings import LocateSettings

__all__ = [
    "LocateSettings",
    "ParticleFit",
    "detect_particles",
    "locate_particles",
    "refine_particles",
]
