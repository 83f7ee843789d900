"""Flow reconstruction: matrix-free lines of sight, MLOS/MART, ideal particle volumes, 3D PIV
of volumes (via ``lffsi_jax.correlate``), vorticity, and the vortex-ring study."""

from lffsi_jax.flow._field import VectorField, field_from_piv, volume_piv
from lffsi_jax.flow._ideal import particle_volume
from lffsi_jax.flow._mart import MARTResult, mart, mlos, projection_error, quality, uniform_init
from lffsi_jax.flow._project import back_project, forward_project
from lffsi_jax.flow._projector import (
    CallableProjector,
    Projector,
    RayProjector,
    ViewGeometry,
    coverage,
    fit_geometry,
)
from lffsi_jax.flow._study import StudyConfig, run_study
from lffsi_jax.flow._views import blur_views, chief_ray, particle_views, surface_views
from lffsi_jax.flow._volume import VolumeGrid
from lffsi_jax.flow._vorticity import to_physical, velocity_gradient, vorticity

__all__ = [
    "CallableProjector", "MARTResult", "Projector", "RayProjector", "StudyConfig", "VectorField",
    "ViewGeometry", "VolumeGrid", "back_project", "blur_views", "chief_ray", "coverage", "field_from_piv", "fit_geometry",
    "forward_project", "mart", "mlos", "particle_views", "particle_volume", "projection_error", "quality",
    "run_study", "surface_views", "to_physical", "uniform_init", "velocity_gradient", "volume_piv", "vorticity",
]
