"""The reconstructed point cloud of one frame: points with residual, confidence and a flag."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float


class PointCloud(eqx.Module):
    """Surface points of one frame (n = number of correlation windows; failed ones flagged).

    xyz: (n, 3) world position, mm (NaN where not ``valid``).
    residual: (n,) RMS reprojection error of the triangulated bundle over its views, lenslets
        (microlens units).
    confidence: (n,) in [0, 1]: inlier fraction × SNR weight, where the inlier fraction is the
        share of the K disparities that passed the SNR threshold and the RANSAC line, and the
        SNR weight is 1 − snr_threshold / median SNR of the inliers (0 at the threshold,
        → 1 for unambiguous peaks); 0 where not ``valid``.
    sigma: (n, 3) 1σ triangulation uncertainty of x, y, z, mm.
    valid: (n,) the point passed every check (SNR, RANSAC inliers ≥ min, inlier fraction,
        triangulation converged, finite, window texture, median test of the slope).
    st: (n, 2) where the point is seen in the reference view (its window's information
        centroid, or the window centre), lenslets.
    slope: (n,) RANSAC disparity slope (microlens units per px of (u, v)).
    inlier_fraction: (n,).
    counts: window grid shape (rows, cols) the points came from (static).
    """

    xyz: Float[ArrayLike, "n 3"]
    residual: Float[ArrayLike, " n"]
    confidence: Float[ArrayLike, " n"]
    sigma: Float[ArrayLike, "n 3"]
    valid: Bool[ArrayLike, " n"]
    st: Float[ArrayLike, "n 2"]
    slope: Float[ArrayLike, " n"]
    inlier_fraction: Float[ArrayLike, " n"]
    counts: tuple = eqx.field(static=True, default=(0, 0))

    @property
    def n_valid(self) -> int:
        return int(jnp.sum(self.valid))

    def valid_arrays(self) -> dict[str, np.ndarray]:
        """The valid points only, as numpy: ``xyz`` (m, 3) mm, ``residual``, ``confidence`` (m,)."""
        v = np.asarray(self.valid)
        return {
            "xyz": np.asarray(self.xyz)[v],
            "residual": np.asarray(self.residual)[v],
            "confidence": np.asarray(self.confidence)[v],
        }
