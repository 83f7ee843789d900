"""Correlation kernels shared by 2D disparity/PIV and 3D PIV: window grids, batched FFT
correlation, subpixel peaks with SNR, normalised median validation, window deformation and
multigrid multipass PIV."""

from lffsi_jax.correlate._deform import (
    deform_pair,
    interp_matrix,
    resample,
    spline_coefficients,
    warp,
)
from lffsi_jax.correlate._fft import correlate_windows, pair_overlap, window_weights
from lffsi_jax.correlate._gridcorr import batch_invariant
from lffsi_jax.correlate._multipass import PIVResult, piv, piv2d, piv3d, piv_stack
from lffsi_jax.correlate._peak import Peaks, find_peaks, unbias_overlap
from lffsi_jax.correlate._piv_settings import TABLE2_OVERLAPS, TABLE2_WINDOWS, PIVSettings
from lffsi_jax.correlate._validate import normalized_median_test, replace_outliers
from lffsi_jax.correlate._windows import WindowGrid, extract_at, extract_windows, window_grid

__all__ = [
    "TABLE2_OVERLAPS",
    "TABLE2_WINDOWS",
    "PIVResult",
    "PIVSettings",
    "Peaks",
    "WindowGrid",
    "batch_invariant",
    "correlate_windows",
    "deform_pair",
    "extract_at",
    "extract_windows",
    "find_peaks",
    "interp_matrix",
    "normalized_median_test",
    "pair_overlap",
    "piv",
    "piv2d",
    "piv3d",
    "piv_stack",
    "replace_outliers",
    "resample",
    "spline_coefficients",
    "unbias_overlap",
    "warp",
    "window_grid",
    "window_weights",
]
