"""Clusters of overlapping particles for the joint fit (``_joint.py``): particles whose patches
overlap in some view are grouped, at most ``size`` to a cluster (grown from the brightest
unassigned particle by its nearest overlapping neighbours); clusters that could touch are put in
different colour groups, so the clusters of a group are fitted at once (vmapped) and a sweep over
the groups stays a block coordinate descent on the joint misfit. Particles with no overlapping
neighbour stay single (fitted alone, ``_colour.py``)."""

from __future__ import annotations

import numpy as np

from lffsi_jax._types import FloatLike, NumArray
from lffsi_jax.track._colour import _round_up

_ROWS = 256  # particles per block of the pairwise distance computation


def _nearest(st: np.ndarray) -> np.ndarray:
    """``(N, N)`` smallest over the views of the largest per-axis image offset, px."""
    n = st.shape[0]
    d = np.empty((n, n), np.float32)
    for a in range(0, n, _ROWS):
        d[a : a + _ROWS] = np.abs(st[a : a + _ROWS, None] - st[None]).max(axis=-1).min(axis=-1)
    np.fill_diagonal(d, np.inf)
    return d


def _grow(p: int, d: np.ndarray, free: np.ndarray, overlap: float, size: int) -> list[int]:
    members = [p]
    free[p] = False
    while len(members) < size:
        near = d[members].min(axis=0)
        near[~free] = np.inf
        q = int(np.argmin(near))
        if near[q] > overlap:
            break
        members.append(q)
        free[q] = False
    return members


def _colour(conflict: np.ndarray) -> np.ndarray:
    colour = np.full(conflict.shape[0], -1)
    for c_id in range(conflict.shape[0]):
        used = set(colour[conflict[c_id]].tolist())
        c = 0
        while c in used:
            c += 1
        colour[c_id] = c
    return colour


def clusters(
    st: NumArray, order: NumArray, overlap: FloatLike, gap: FloatLike, size: int, pad: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Clusters of particles seen at view pixels ``st (N, K, 2)``, taken in ``order``
    (brightest first): two particles overlap when their images lie within ``overlap`` px per
    axis in some view; a cluster holds at most ``size`` of them; two clusters conflict when a
    member of one lies within ``gap`` px of a member of the other in some view.

    Returns ``singles (C1, G1)``: the particles without an overlapping neighbour in colour groups
    (as ``colour_groups``), and ``joint (C2, G2, size)``: the clusters of ≥ 2 in colour groups,
    each padded with ``N``; C and G rounded up to multiples of ``pad`` (fewer recompilations)."""
    st = np.asarray(st, np.float32)
    n = st.shape[0]
    d = _nearest(st) if n else np.zeros((0, 0), np.float32)
    free = np.ones(n, bool)
    found = [_grow(int(p), d, free, float(overlap), size) for p in order if free[p]]
    single = [c[0] for c in found if len(c) == 1]
    multi = [c for c in found if len(c) > 1]
    out = []
    for units in ([[p] for p in single], multi):
        owner = np.full(n, -1)
        for i, c in enumerate(units):
            owner[c] = i
        touch = (d <= gap) & (owner[:, None] >= 0) & (owner[None, :] >= 0)
        conflict = np.zeros((len(units), len(units)), bool)
        a, b = np.nonzero(touch)
        conflict[owner[a], owner[b]] = True
        np.fill_diagonal(conflict, False)
        colour = _colour(conflict) if units else np.zeros(0, int)
        n_col = int(colour.max()) + 1 if len(units) else 0
        groups = [[u for u, c in zip(units, colour, strict=True) if c == k] for k in range(n_col)]
        width = max((len(g) for g in groups), default=1)
        arr = np.full((_round_up(n_col, pad), _round_up(width, pad), size), n, np.int32)
        for k, g in enumerate(groups):
            for j, u in enumerate(g):
                arr[k, j, : len(u)] = u
        out.append(arr)
    return out[0][:, :, 0], out[1]
