"""Method of snapshots: the ``n×n`` temporal correlation ``C = X Xᵀ``, accumulated over pixel
blocks in one pass over the data, then ``eigh``: ``C = U Λ Uᵀ``, ``σ = √λ``.

Cost: one GEMM, ``2 n² p`` FLOPs, reading ``X`` once.

Accuracy: a plain float32 ``X Xᵀ`` has entry errors ~ ε·‖x_i‖‖x_j‖, dominated by the mean image,
so ``σ_i`` would carry relative errors ~ ε·(σ₁/σ_i)². Each pixel block is therefore split into its
temporal mean ``m_b`` and fluctuation ``x'_b = x_b - m_b``, and the three parts of
``X Xᵀ = X'X'ᵀ + v 1ᵀ + 1 vᵀ + ‖m‖² 1 1ᵀ`` (``v = X' m``) are accumulated separately
(Kahan-compensated over blocks) and assembled and diagonalised in float64. This is exact algebra,
not mean subtraction: the POD is still that of the raw ``X`` (mode 1 ≈ the mean image).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from lffsi_jax.separate._blocks import check_matrix, fold_blocks, kahan_add
from lffsi_jax.separate._result import POD


def _gram_update(acc, xb):
    a, v, s = acc
    xb = xb.astype(jnp.float32)
    m = jnp.mean(xb, axis=0)
    xc = xb - m[None, :]
    ab = jax.lax.dot_general(xc, xc, (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32)
    return kahan_add(a, ab), kahan_add(v, xc @ m), kahan_add(s, jnp.sum(m * m))


gram_update = jax.jit(_gram_update)
gram_update.__doc__ = """One streaming step of the centred correlation accumulator (see module doc).
``acc = ((A, c), (v, c), (s, c))``; :func:`gram_matrix` turns it into ``X Xᵀ``."""


def gram_init(n: int):
    """Zero accumulator for :func:`gram_update` (``n`` frames)."""
    z = jnp.zeros((n, n), jnp.float32)
    zv = jnp.zeros((n,), jnp.float32)
    zs = jnp.zeros((), jnp.float32)
    return (z, z), (zv, zv), (zs, zs)


def gram_matrix(acc) -> np.ndarray:
    """``X Xᵀ`` as a float64 NumPy ``(n, n)`` array from a :func:`gram_update` accumulator."""
    (a, ac), (v, vc), (s, sc) = acc
    a = np.asarray(a, np.float64) - np.asarray(ac, np.float64)
    v = np.asarray(v, np.float64) - np.asarray(vc, np.float64)
    s = float(s) - float(sc)
    return a + v[:, None] + v[None, :] + s


@eqx.filter_jit
def gram_accumulate(x: Float[ArrayLike, "n p"], block_size: int | None = None):
    """Centred correlation accumulator of ``X`` over column blocks of ``block_size`` pixels."""
    check_matrix(x)
    return fold_blocks(_gram_update, gram_init(x.shape[0]), x, block_size)


def gram(x, block_size: int | None = None) -> np.ndarray:
    """``X Xᵀ`` (float64 NumPy) accumulated over column blocks of ``block_size`` pixels."""
    return gram_matrix(gram_accumulate(jnp.asarray(x), block_size))


def pod_from_gram(c, n_pixels: int, rank: int | None = None) -> POD:
    """:class:`POD` from a correlation matrix ``C`` ``(n, n)``: float64 ``eigh``, descending,
    ``rank`` modes (None: all), returned as float32. Each temporal mode gets a non-negative sum
    (mode 1 = positive mean), so the signs are reproducible."""
    c = np.asarray(c, np.float64)
    if c.ndim != 2 or c.shape[0] != c.shape[1]:
        raise ValueError(f"pod_from_gram: expected a square (n, n) matrix, got {c.shape}")
    n = c.shape[0]
    r = n if rank is None else int(rank)
    if not 1 <= r <= n:
        raise ValueError(f"rank must be in [1, n_frames={n}], got {rank}; ask for fewer modes")
    lam, u = np.linalg.eigh(0.5 * (c + c.T))
    lam, u = lam[::-1][:r], u[:, ::-1][:, :r]
    u = u * np.where(u.sum(axis=0) < 0, -1.0, 1.0)[None, :]
    sigma = np.sqrt(np.maximum(lam, 0.0))
    return POD(
        jnp.asarray(sigma, jnp.float32),
        jnp.asarray(u, jnp.float32),
        jnp.asarray(np.trace(c), jnp.float32),
        int(n_pixels),
        "snapshots",
    )


def snapshots(
    x: Float[ArrayLike, "n p"], *, rank: int | None = None, block_size: int | None = None
) -> POD:
    """Full (or ``rank``-truncated) POD of ``X`` ``(n_frames, n_pixels)``, method of snapshots.

    The pass over the data is jitted (``gram_accumulate``); the ``n×n`` eigenproblem runs in
    float64 LAPACK. ``block_size`` pixels per block (None: one GEMM); the result does not depend on
    it beyond float32 rounding.
    """
    x = jnp.asarray(x)
    return pod_from_gram(gram(x, block_size), x.shape[1], rank)
