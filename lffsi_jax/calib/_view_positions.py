"""Where the views of another sampling kernel look from, measured on the calibration's dots.

The DLFC's (u, v) are those of the views the target was decoded with (``view_kernel``). A wider
kernel's views (the Gaussian's, which the surface stage samples) look from elsewhere: near the
microimage edge their taps are tapered and their light centroid moves inwards. The footprint
model (``lightfield.footprint_uv``) predicts that from an ideal disk; on the Table-1 camera it
puts the |uv| = 5 px views at 4.904 px where the dots say 4.919 (RESULTS.md, "Fig. 4 drift
found"), and that 0.3 % of baseline read as a +0.08 % depth-scale error of the plates. Here the
same target images are decoded with the other kernel, their dots found and indexed as for the
fit, and each view's (u, v) is where the fitted DLFC reproduces them best, with a constant image
offset per view beside it: a 4-parameter Gauss-Newton fit per view, every view at once
(``jax.ops.segment_sum`` of the normal equations), robust to misindexed dots.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from lffsi_jax._types import FloatLike, NumArray
from lffsi_jax.calib._dlfc import DLFC
from lffsi_jax.calib._pipeline import Correspondences, view_rows

MIN_DOTS = 20  # a view with fewer measured dots keeps no measured position
_ITERATIONS = 4  # Gauss-Newton steps (the DLFC is near-linear in (u, v): 2 converge)
_OUTLIER = (4.0, 0.1)  # left out: residual > max(factor × median, floor lenslets)


@partial(jax.jit, static_argnames="iterations")
def _gauss_newton(dlfc, xyz, st, view, weight, uv0, aspect, iterations: int = _ITERATIONS):
    """Per view (u, v) and a constant image offset (Δs, Δt) minimising
    Σ weight · |(DLFC(x, u, v) + offset − st) ⊙ (1, aspect)|²: (K, 2) positions, (K, 2)
    offsets (lenslets), the (n,) residual lengths (pitches)."""
    k = uv0.shape[0]
    scale = jnp.stack([jnp.ones_like(aspect), aspect])

    def residuals(par):
        uv, off = par[:, :2], par[:, 2:]
        r = jax.vmap(lambda p, u, o, s: (dlfc(p, u) + o - s) * scale)(xyz, uv[view], off[view], st)
        j_uv = jax.vmap(jax.jacfwd(lambda u, p: dlfc(p, u) * scale))(uv[view], xyz)
        j_off = jnp.broadcast_to(jnp.diag(scale), j_uv.shape)
        return r, jnp.concatenate([j_uv, j_off], axis=-1)  # (n, 2), (n, 2, 4)

    def step(_, par):
        r, jac = residuals(par)
        jtj = jnp.einsum("nij,nik,n->njk", jac, jac, weight)
        jtr = jnp.einsum("nij,ni,n->nj", jac, r, weight)
        a = jax.ops.segment_sum(jtj, view, k) + 1e-9 * jnp.eye(4)[None]
        b = jax.ops.segment_sum(jtr, view, k)
        return par - jnp.linalg.solve(a, b[..., None])[..., 0]

    par0 = jnp.concatenate([uv0, jnp.zeros_like(uv0)], axis=-1)
    par = jax.lax.fori_loop(0, iterations, step, par0)
    r, _ = residuals(par)
    return par[:, :2], par[:, 2:], jnp.linalg.norm(r, axis=-1)


def fit_view_positions(
    dlfc: DLFC, corr: Correspondences, uv: NumArray, *, aspect: FloatLike = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Measured (u, v) of each view of ``uv`` in the frame of ``dlfc``.

    Args:
        dlfc: the fitted model. corr: dots of views decoded with another kernel (xyz mm, the
            nominal uv px of their view, st lenslets). uv: (K, 2) the nominal views, px (dots
            of other views are left out).
        aspect: lenslet row spacing / pitch (√3/2 hexagonal), Δt's weight.

    Returns:
        positions (K, 2) px, the centre view (0, 0) exactly; NaN for views with fewer than
        ``MIN_DOTS`` dots. counts (K,): the inlier dots per view.
    """
    uv = np.asarray(uv, np.float64)
    view, ours = view_rows(corr.uv, uv)  # dots of views not in ``uv`` are left out
    view = view[ours]
    if view.size == 0:
        return np.full(uv.shape, np.nan), np.zeros(len(uv), int)
    dtype = dlfc.coeffs.dtype
    args = (
        jnp.asarray(np.asarray(corr.xyz)[ours], dtype),
        jnp.asarray(np.asarray(corr.st)[ours], dtype),
        jnp.asarray(view, jnp.int32),
    )
    weight = np.ones(len(view), np.float32)
    for _ in range(2):  # the second pass without the first's gross outliers
        pos, _, err = _gauss_newton(
            dlfc, *args, jnp.asarray(weight, dtype), jnp.asarray(uv, dtype), jnp.asarray(aspect)
        )
        err = np.asarray(err)
        weight = (err <= max(_OUTLIER[0] * np.median(err), _OUTLIER[1])).astype(np.float32)
    counts = np.bincount(view, weights=weight, minlength=len(uv)).astype(int)
    pos = np.asarray(pos, np.float64)
    pos[counts < MIN_DOTS] = np.nan
    pos[np.all(uv == 0, axis=1)] = 0.0  # the centre view looks from the centre (symmetry)
    return pos, counts
