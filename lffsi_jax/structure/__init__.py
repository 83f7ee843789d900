"""Surface reconstruction by disparity bundling: disparities between the centre and every other
perspective, RANSAC through the origin, inverse-DLFC triangulation, IC-GN refinement, fitted
surfaces, curvature and surface velocity."""

from lffsi_jax.structure._bundle import BundleConfig, bundle_points, reconstruct, split_reference
from lffsi_jax.structure._curvature import (
    height_curvature,
    max_principal_curvature,
    principal_curvatures,
)
from lffsi_jax.structure._disparity import Disparities, measure_disparities
from lffsi_jax.structure._frames import (
    SurfaceSettings,
    bundle_uv,
    default_uv_radius,
    fit_surface,
    frame_key,
    frame_views,
    reconstruct_frame,
    reconstruct_frames,
    surface_settings,
)
from lffsi_jax.structure._icgn import ICGNResult, icgn_refine
from lffsi_jax.structure._motion import surface_velocity
from lffsi_jax.structure._pointcloud import PointCloud
from lffsi_jax.structure._ransac import LineFit, ransac_slope
from lffsi_jax.structure._surface_fit import (
    HeightGrid,
    Polynomial,
    fit_polynomial,
    fit_smooth_surface,
)

__all__ = [
    "BundleConfig",
    "Disparities",
    "HeightGrid",
    "ICGNResult",
    "LineFit",
    "PointCloud",
    "Polynomial",
    "SurfaceSettings",
    "bundle_points",
    "bundle_uv",
    "default_uv_radius",
    "fit_polynomial",
    "fit_smooth_surface",
    "fit_surface",
    "frame_key",
    "frame_views",
    "height_curvature",
    "icgn_refine",
    "max_principal_curvature",
    "measure_disparities",
    "principal_curvatures",
    "ransac_slope",
    "reconstruct",
    "reconstruct_frame",
    "reconstruct_frames",
    "split_reference",
    "surface_settings",
    "surface_velocity",
]
