"""Flow reconstruction: matrix-free lines of sight, MLOS/MART, ideal particle volumes, 3D PIV
of volumes (via ``lffsi_jax.correlate``) and vorticity; the stage driver (``flow_settings``,
``raw_views``, ``reconstruct_volume``, ``pair_field``, ``reconstruct_pairs``)."""

from lffsi_jax.flow._field import VectorField, field_from_piv, volume_piv
from lffsi_jax.flow._ideal import particle_volume
from lffsi_jax.flow._mart import MARTResult, mart, mlos, projection_error, quality, uniform_init
from lffsi_jax.flow._mart_settings import MARTSettings
from lffsi_jax.flow._project import back_project, forward_project
from lffsi_jax.flow._projector import (
    CallableProjector,
    Projector,
    RayProjector,
    ViewGeometry,
    coverage,
    fit_geometry,
)
from lffsi_jax.flow._reconstruct import (
    FlowSettings,
    background,
    flow_geometry,
    flow_settings,
    ideal_field,
    object_lenslet_mm,
    pair_field,
    raw_views,
    reconstruct_pairs,
    reconstruct_volume,
    view_resample,
)
from lffsi_jax.flow._rectify import ViewWarp, rectify_views
from lffsi_jax.flow._series import FlowSeries
from lffsi_jax.flow._views import blur_views, chief_ray, particle_views, surface_views
from lffsi_jax.flow._volume import VolumeGrid
from lffsi_jax.flow._vorticity import to_physical, velocity_gradient, vorticity

__all__ = [
    "CallableProjector",
    "FlowSeries",
    "FlowSettings",
    "MARTResult",
    "MARTSettings",
    "Projector",
    "RayProjector",
    "VectorField",
    "ViewGeometry",
    "ViewWarp",
    "VolumeGrid",
    "back_project",
    "background",
    "blur_views",
    "chief_ray",
    "coverage",
    "field_from_piv",
    "fit_geometry",
    "flow_geometry",
    "flow_settings",
    "forward_project",
    "ideal_field",
    "mart",
    "mlos",
    "object_lenslet_mm",
    "pair_field",
    "particle_views",
    "particle_volume",
    "projection_error",
    "quality",
    "raw_views",
    "reconstruct_pairs",
    "reconstruct_volume",
    "rectify_views",
    "surface_views",
    "to_physical",
    "uniform_init",
    "velocity_gradient",
    "view_resample",
    "volume_piv",
    "vorticity",
]
