"""Which microimage centres the calibration decodes with: the lattice model's or each lens's own.

The lattice model (origin + basis) averages the white image's noise over every lenslet and is
the better estimate for a regular array (its centres lie 0.01 px from the truth on the
Table-1 crops). An irregular array (lenslet pitch jitter) puts each microimage up to a few
tenths of a pixel off the model; decoding at the model centres then samples every lenslet at
the wrong (u, v), a disparity error that grows with |z| (2 % jitter: reprojection RMS 0.096
lenslets with the model centres, 0.048 with the per-lens centres). Per-lens centres carry
their own measurement error, though (regular hexagonal array: 0.015 / 0.017 px RMS in x / y
against the truth, the model 0.009 / 0.004; a 2 % jittered hexagonal array 0.023 px, with the
joint disc model of ``lightfield._discs``, RESULTS.md "Calibration column, fourth pass"), so
:func:`calib.calibrate` tries them only when the measured centres leave the model by more than
:data:`PER_LENS_PX` and keeps them only when they fit the dots better.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from lffsi_jax.lightfield import STATUS, LensletGrid

PER_LENS_PX = 0.1  # RMS per axis of measured − model centres above which per-lens centres are tried


def own_lenses(grid: LensletGrid) -> np.ndarray:
    """(n_t, n_s) bool: valid lenslets of status ``ok`` (their own centre was measured)."""
    return np.asarray(grid.valid) & (np.asarray(grid.status) == STATUS.index("ok"))


def lens_offset_px(grid: LensletGrid) -> float:
    """RMS per axis (px) of the measured microimage centres about the lattice model over the
    ``ok`` lenslets (``grid.residual``); 0 when none was measured."""
    own = own_lenses(grid)
    if not own.any():
        return 0.0
    return float(np.sqrt(np.mean(np.asarray(grid.residual, np.float64)[own] ** 2)))


def per_lens_grid(grid: LensletGrid) -> LensletGrid:
    """``grid`` with each ``ok`` lenslet's measured centre (model + residual) instead of the
    lattice model's; other lenslets keep the model centre."""
    own = jnp.asarray(own_lenses(grid))[..., None]
    model = grid.model_centers()
    centers = jnp.where(own, model + grid.residual, model)
    return eqx.tree_at(lambda g: g.centers, grid, centers)
