"""The part of the perspective views that the sensor covers.

A lenslet whose microimage hangs off the sensor (on a hexagonal grid the last lenslet of every
other row, half a pitch further out) gives samples of 0 or of a part of its footprint, and
the half-pitch resampling along s mixes them into the next view columns (``resample_rows``).
That dark band sits at the same view pixels in every view: it correlates at zero disparity,
pulls the windows beside it towards zero disparity (a per-window depth bias of +0.3 … +0.7
microlenses on a 0° plate at −8 mm, RESULTS.md, "Hexagonal 0° plates") and lends them a
texture the plate does not have. :func:`view_box` finds the view pixels where every view's
sampling footprint lies wholly on the sensor; :func:`hold_box` replaces what lies outside by
the nearest covered sample, and the final pass treats it as outside the view
(``measure_disparities(box=)``).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import NumArray
from lffsi_jax.lightfield import perspective_views

COVERED = 0.99  # the smallest share of a sample's footprint on the sensor that counts as covered
MARGIN_PX = 4.0  # farther than this inside the sensor a footprint is covered (kernel reach < 4)


def view_box(grid, uv: NumArray, kernel: str, resample: int) -> tuple | None:
    """((r0, r1), (c0, c1)): the largest box of view pixels (rows r0 ≤ i < r1, columns c0 ≤ j <
    c1 of the (n_t, resample·n_s) views) where every view in ``uv`` (K, 2) px, sampled by
    ``kernel``, has at least :data:`COVERED` of its footprint on the sensor; None where that is
    every pixel (nothing to hold). Coverage is the views of an all-ones image (the same decoder,
    so the same footprints); the box is peeled from the border, the worst border line first.
    Raises ValueError where no view pixel is covered."""
    uv = np.asarray(uv, np.float32)
    centres = np.asarray(grid.centers, np.float64)
    h, w = grid.image_shape
    reach = float(np.max(np.abs(uv))) + MARGIN_PX
    lo, hi = centres.reshape(-1, 2).min(0) - reach, centres.reshape(-1, 2).max(0) + reach
    if lo[0] >= 0 and lo[1] >= 0 and hi[0] <= w - 1 and hi[1] <= h - 1:
        return None  # every footprint lies well inside the sensor: no decoding needed
    ones = jnp.ones(grid.image_shape, jnp.float32)
    cover, _ = perspective_views(ones, grid, jnp.asarray(uv), resample=resample, kernel=kernel)
    good = np.asarray(cover).min(0) >= COVERED
    r0, r1, c0, c1 = 0, good.shape[0], 0, good.shape[1]
    while r1 > r0 and c1 > c0:
        g = good[r0:r1, c0:c1]
        bad = {"r0": 1 - g[0].mean(), "r1": 1 - g[-1].mean()}
        bad |= {"c0": 1 - g[:, 0].mean(), "c1": 1 - g[:, -1].mean()}
        side = max(bad, key=bad.get)
        if bad[side] == 0:
            break
        r0, r1 = r0 + (side == "r0"), r1 - (side == "r1")
        c0, c1 = c0 + (side == "c0"), c1 - (side == "c1")
    if r1 <= r0 or c1 <= c0:
        raise ValueError(
            "no view pixel has its sampling footprint on the sensor in every view; is the "
            "lenslet grid the sensor's (calibration of another crop)? try a smaller uv_radius"
        )
    if (r0, r1, c0, c1) == (0, good.shape[0], 0, good.shape[1]):
        return None
    return (r0, r1), (c0, c1)


def box_bounds(shape: tuple, box: tuple | None) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), (2,) each, px: the first and last row and column a sample may lie at, in views
    of ``shape`` (T, S) (``box`` None) or in ``box``."""
    if box is None:
        return np.zeros(2, np.float32), np.asarray(shape, np.float32) - 1.0
    return (
        np.asarray([b[0] for b in box], np.float32),
        np.asarray([b[1] - 1 for b in box], np.float32),
    )


def hold_box(views: Float[ArrayLike, "*k T S"], box: tuple) -> Float[ArrayLike, "*k T S"]:
    """``views`` with every pixel outside ``box`` ((r0, r1), (c0, c1)) replaced by the nearest
    pixel inside it (a constant extension: no edge, no texture outside the box)."""
    (r0, r1), (c0, c1) = box
    rows = np.clip(np.arange(views.shape[-2]), r0, r1 - 1)
    cols = np.clip(np.arange(views.shape[-1]), c0, c1 - 1)
    return jnp.take(jnp.take(views, rows, axis=-2), cols, axis=-1)
