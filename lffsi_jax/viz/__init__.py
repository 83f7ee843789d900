"""Figures of a run (matplotlib 2D, pyvista off-screen 3D; headless) and the calibration report."""

from lffsi_jax.viz._calreport import calibration_report, report_folder
from lffsi_jax.viz._figures import (
    cross_section,
    depth_error,
    pod_spectrum,
    run_figures,
    surface_3d,
    time_trace,
)

__all__ = [
    "calibration_report",
    "cross_section",
    "depth_error",
    "pod_spectrum",
    "report_folder",
    "run_figures",
    "surface_3d",
    "time_trace",
]
