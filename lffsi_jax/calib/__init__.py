"""Calibration: ``calibrate`` (white + dot-target images → grid + DLFC), dot detection and
indexing, the DLFC polynomial, inverse-DLFC triangulation, camera refinement."""

from lffsi_jax.calib._calfile import Calibration, load_calibration, save_calibration
from lffsi_jax.calib._calibrate import (
    CalibrationError,
    CalibrationResult,
    DepthReport,
    calibrate,
    provenance_inputs,
    select_order,
)
from lffsi_jax.calib._dlfc import (
    DLFC,
    FitReport,
    IllConditionedFit,
    default_z_order,
    dlfc_map,
    exponents,
    fit_dlfc,
)
from lffsi_jax.calib._dots import Dots, GridIndex, detect_dots, index_grid
from lffsi_jax.calib._pipeline import (
    Correspondences,
    ViewDiagnostics,
    ViewGeometry,
    axis_shift,
    depth_correspondences,
    group_by_point,
    view_correspondences,
    view_geometry,
    view_grid,
)
from lffsi_jax.calib._refine import PARAMETERS, Refinement, refine_camera
from lffsi_jax.calib._target import Target, load_target
from lffsi_jax.calib._triangulate import Triangulation, triangulate

__all__ = [
    "DLFC",
    "PARAMETERS",
    "Calibration",
    "CalibrationError",
    "CalibrationResult",
    "Correspondences",
    "DepthReport",
    "Dots",
    "FitReport",
    "GridIndex",
    "IllConditionedFit",
    "Refinement",
    "Target",
    "Triangulation",
    "ViewDiagnostics",
    "ViewGeometry",
    "axis_shift",
    "calibrate",
    "default_z_order",
    "depth_correspondences",
    "detect_dots",
    "dlfc_map",
    "exponents",
    "fit_dlfc",
    "group_by_point",
    "index_grid",
    "load_calibration",
    "load_target",
    "provenance_inputs",
    "refine_camera",
    "save_calibration",
    "select_order",
    "triangulate",
    "view_correspondences",
    "view_geometry",
    "view_grid",
]
