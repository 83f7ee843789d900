"""Light-field decoding: white image → lenslet grid → light field L[s, t, u, v] → perspective views
(hexagonal lattices resampled onto a rectangular (s, t) grid)."""

from lffsi_jax.lightfield._decode import (
    KERNELS,
    LightField,
    decode,
    perspective_views,
    resample_rows,
    views_numpy_reference,
)
from lffsi_jax.lightfield._fit import fit_grid
from lffsi_jax.lightfield._footprint import aperture_radius, footprint_uv
from lffsi_jax.lightfield._grid import (
    STATUS,
    LensletGrid,
    grid_from_arrays,
    grid_to_arrays,
    load_grid,
    row_shift,
    save_grid,
)
from lffsi_jax.lightfield._sample import GAUSSIAN_WINDOW, bilinear, median3x3

__all__ = [
    "GAUSSIAN_WINDOW",
    "KERNELS",
    "STATUS",
    "LensletGrid",
    "LightField",
    "aperture_radius",
    "bilinear",
    "decode",
    "fit_grid",
    "footprint_uv",
    "grid_from_arrays",
    "grid_to_arrays",
    "load_grid",
    "median3x3",
    "perspective_views",
    "resample_rows",
    "row_shift",
    "save_grid",
    "views_numpy_reference",
]
