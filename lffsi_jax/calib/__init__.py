"""Calibration: dot-target detection, DLFC polynomial, inverse-DLFC triangulation, camera refinement."""

from lffsi_jax.calib._calfile import Calibration, load_calibration, save_calibration
from lffsi_jax.calib._dlfc import (
    DLFC,
    FitReport,
    IllConditionedFit,
    default_z_order,
    dlfc_map,
    exponents,
    fit_dlfc,
)
from lffsi_jax.calib._pipeline import (
    Correspondences,
    axis_shift,
    depth_correspondences,
    group_by_point,
    view_grid,
)
from lffsi_jax.calib._refine import PARAMETERS, Refinement, refine_camera
from lffsi_jax.calib._target import Dots, Target, detect_dots, index_grid, load_target
from lffsi_jax.calib._triangulate import Triangulation, triangulate

__all__ = [
    "DLFC",
    "PARAMETERS",
    "Calibration",
    "Correspondences",
    "Dots",
    "FitReport",
    "IllConditionedFit",
    "Refinement",
    "Target",
    "Triangulation",
    "axis_shift",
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
    "refine_camera",
    "save_calibration",
    "triangulate",
    "view_grid",
]
