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
# a higher order only where the dots span this much of the lenslet grid along both axes
# (measured: full cards 0.76–0.88 on the test and matrix crops, the matrix's ±2 mm card 0.67)
SPAN = 0.72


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


def spans_field(st: NumArray, field: tuple[int, int] | None) -> bool:
    """Whether the dots' image positions ``st (n, 2)`` lenslets span at least :data:`SPAN` of
    the lenslet grid ``field = (n_s, n_t)`` along both axes (None: assumed)."""
    if field is None or len(st) == 0:
        return field is None
    extent = np.ptp(np.asarray(st, float), axis=0)
    return bool(np.all(extent >= SPAN * (np.asarray(field, float) - 1.0)))


def choose_order(
    xyz: NumArray,
    uv: NumArray,
    st: NumArray,
    *,
    aspect: float = 1.0,
    z_order: int | None = None,
    field: tuple[int, int] | None = None,
) -> tuple[int, int, tuple[tuple[int, float], ...]]:
    """``(order, z_order, ((order, held-out RMS), ...))`` over :data:`CANDIDATES`: the order with
    the lowest held-out RMS (ties: the lower order). ``z_order`` None: ``default_z_order`` of
    each order and the depths present; else used for the orders it is valid for. ``field``:
    the lenslet grid ``(n_s, n_t)``; where the dots do not span it (:func:`spans_field`: a card
    smaller than the view) the lowest order is kept, since the held-out dots all lie on the
    card and cannot see how a higher order extrapolates beyond it (robustness matrix: a ±2 mm
    card's quartic DLFC puts the plates beyond it 0.18 microlenses off, the cubic 0.08)."""
    n_depths = np.unique(np.round(np.asarray(xyz)[:, 2], 6)).size
    table, degrees = [], {}
    for order in CANDIDATES:
        zo = default_z_order(order, n_depths) if z_order is None else int(z_order)
        zo = zo if zo == 0 or zo > order else 0
        degrees[order] = zo
        table.append((order, held_out_rms(xyz, uv, st, order=order, z_order=zo, aspect=aspect)))
    best = min(table, key=lambda t: (t[1], t[0]))[0]
    if not spans_field(st, field):
        best = CANDIDATES[0]
    return best, degrees[best], tuple(table)
