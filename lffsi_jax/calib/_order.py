"""``order="auto"``: the DLFC order chosen by cross-validation over the target's dots.

A cubic DLFC misses a distorting main lens (robustness matrix: 0.011 lenslets of model error at
k1 = 2e-3 mm⁻², plates 3× the bar), a quartic one follows it but spends 126 coefficients per
axis on a lens that does not need them. The reprojection RMS of the fit cannot choose: it always
falls with more terms. The held-out RMS can: the dots are split into folds by physical dot (a
held-out dot is unseen in every view and depth), each fold is predicted by the polynomial fitted
to the others, and the order with the lower held-out RMS wins. Measured on the robustness
matrix's Table-1 crop (5 folds): no distortion 0.04552 (cubic) vs 0.04572 (quartic) → cubic;
k1 = 2e-3 mm⁻² 0.04818 vs 0.04561 → quartic.
"""

from __future__ import annotations

import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.calib._dlfc import (
    IllConditionedFit,
    _padded,
    default_z_order,
    dlfc_map,
    fit_dlfc,
)

CANDIDATES = (3, 4)  # DLFC orders tried by order="auto"
FOLDS = 5


def held_out_rms(
    xyz: NumArray,
    uv: NumArray,
    st: NumArray,
    *,
    order: int,
    z_order: int,
    aspect: float = 1.0,
    folds: int = FOLDS,
    seed: int = 0,
) -> float:
    """Cross-validated reprojection RMS (lenslet pitches, Δt scaled by ``aspect``) of a DLFC of
    ``order`` / ``z_order`` over correspondences ``xyz (n, 3)``, ``uv (n, 2)``, ``st (n, 2)``,
    in ``folds`` folds of whole dots; inf when a fold cannot determine the polynomial."""
    xyz, uv, st = (np.asarray(a, np.float64) for a in (xyz, uv, st))
    _, dot = np.unique(np.round(xyz, 6), axis=0, return_inverse=True)
    dot = dot.reshape(-1)
    fold = np.random.default_rng(seed).integers(0, folds, dot.max() + 1)[dot]
    err2 = np.zeros(len(xyz))
    for f in range(folds):
        test = fold == f
        if not test.any():
            continue
        try:
            model, _ = fit_dlfc(
                xyz[~test], uv[~test], st[~test], order=order, z_order=z_order, aspect=aspect
            )
        except IllConditionedFit:
            return float("inf")
        n, pad = int(test.sum()), _padded(int(test.sum()))  # one compiled map for all folds
        q = np.pad(xyz[test], ((0, pad - n), (0, 0)), mode="edge")
        w = np.pad(uv[test], ((0, pad - n), (0, 0)), mode="edge")
        r = np.asarray(dlfc_map(model, q, w), np.float64)[:n] - st[test]
        err2[test] = r[:, 0] ** 2 + (aspect * r[:, 1]) ** 2
    return float(np.sqrt(err2.mean()))


def choose_order(
    xyz: NumArray, uv: NumArray, st: NumArray, *, aspect: float = 1.0, z_order: int | None = None
) -> tuple[int, int, tuple[tuple[int, float], ...]]:
    """``(order, z_order, ((order, held-out RMS), ...))`` over :data:`CANDIDATES`: the order with
    the lowest held-out RMS (ties: the lower order). ``z_order`` None: ``default_z_order`` of
    each order and the depths present; else used for the orders it is valid for."""
    n_depths = np.unique(np.round(np.asarray(xyz)[:, 2], 6)).size
    table, degrees = [], {}
    for order in CANDIDATES:
        zo = default_z_order(order, n_depths) if z_order is None else int(z_order)
        zo = zo if zo == 0 or zo > order else 0
        degrees[order] = zo
        table.append((order, held_out_rms(xyz, uv, st, order=order, z_order=zo, aspect=aspect)))
    best = min(table, key=lambda t: (t[1], t[0]))[0]
    return best, degrees[best], tuple(table)
