"""Colour groups of particles whose fitted patches cannot overlap in any view: fitting one
group at a time against the views minus all other particles is a block coordinate descent on
the joint least-squares problem (each group's update lowers the total misfit; neighbours
never update at once, so overlapping or duplicated particles cannot oscillate)."""

from __future__ import annotations

import numpy as np

from lffsi_jax._types import FloatLike, NumArray

_ROWS = 256  # particles per block of the pairwise distance computation


def _round_up(n: int, m: int) -> int:
    return max(m, -(-n // m) * m)


def colour_groups(st: NumArray, order: NumArray, gap: FloatLike, pad: int = 8) -> np.ndarray:
    """Greedy colouring in ``order`` (brightest first) of particles seen at view pixels
    ``st (N, K, 2)``: two particles conflict when, in some view, their images lie within
    ``gap`` px per axis. Returns ``(C, G)`` particle indices per colour (rows in fitting order,
    padded with ``N``), with C and G rounded up to multiples of ``pad`` (fewer recompilations)."""
    st = np.asarray(st, np.float32)
    n = st.shape[0]
    conflict = np.zeros((n, n), bool)
    for a in range(0, n, _ROWS):
        d = np.abs(st[a : a + _ROWS, None] - st[None]).max(axis=-1)  # (rows, N, K)
        conflict[a : a + _ROWS] = d.min(axis=-1) <= gap
    np.fill_diagonal(conflict, False)
    colour = np.full(n, -1)
    for p in order:
        used = set(colour[conflict[p]].tolist())
        c = 0
        while c in used:
            c += 1
        colour[p] = c
    n_col = int(colour.max()) + 1 if n else 0
    members = [np.flatnonzero(colour == c) for c in range(n_col)]
    rank = np.empty(n, int)
    rank[np.asarray(order, int)] = np.arange(n)
    size = max((len(m) for m in members), default=1)
    out = np.full((_round_up(n_col, pad), _round_up(size, pad)), n, np.int32)
    for c, m in enumerate(members):
        out[c, : len(m)] = m[np.argsort(rank[m])]
    return out
