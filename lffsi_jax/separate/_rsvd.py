"""Randomized SVD (Halko, Martinsson & Tropp 2011) of a short-fat snapshot matrix, in passes.

For ``X`` ``(n_frames, n_pixels)`` with ``n ≪ p`` we sketch the temporal range. The test matrix is
``Ω = Xᵀ G`` with ``G`` an ``n×l`` Gaussian (``l = rank + oversample``), so every pass over the data
is the same block product ``Z = Σ_b X_b (X_bᵀ Q)`` and nothing of size ``p`` is random: the result
cannot depend on the pixel block size. ``power_iters = q`` gives the subspace
``span((X Xᵀ)^{q+1} G)``, i.e. HMT's power scheme with ``q + ½`` iterations, each followed by a QR
re-orthonormalisation. A last pass forms ``T = Qᵀ X Xᵀ Q = Σ_b W_bᵀ W_b`` (``W_b = X_bᵀ Q``)
and ``‖X‖_F²``; and the Rayleigh–Ritz step ``T = W Λ Wᵀ`` gives ``σ = √λ``, ``U = Q W`` (the SVD
of ``B = Qᵀ X`` without storing ``B``).

Cost: ``q + 2`` passes, each reading ``X`` once: ``q + 1`` power passes of ``4 n p l`` FLOPs and
the Ritz pass of ``2 n p l + 2 p l²``; each block is read once per pass (both products of a
pass use the same block while it is in cache). The passes run in float32 (Kahan-compensated over
blocks); the ``l×l`` eigenproblem of ``T`` in float64 (a float32 one would cap the small σ).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float, PRNGKeyArray

from lffsi_jax.separate._blocks import check_matrix, fold_blocks, kahan_add
from lffsi_jax.separate._result import POD


def _wt(xb, q):
    """``W_bᵀ = Qᵀ X_b`` ``(l, b)``. Not ``X_bᵀ Q`` ``(b, l)``: XLA:CPU runs that contraction
    over X's leading axis on its generic dot at a third of the speed (measured)."""
    return jax.lax.dot_general(q, xb, (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32)


def _nt(a, b):
    """``a bᵀ`` for row-major ``a`` ``(m, k)``, ``b`` ``(r, k)``."""
    return jax.lax.dot_general(a, b, (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32)


def _power_update(acc, xb, q):
    xb = xb.astype(jnp.float32)
    return kahan_add(acc, _nt(xb, _wt(xb, q)))


def _project_update(acc, xb, q):
    t, e = acc
    xb = xb.astype(jnp.float32)
    wt = _wt(xb, q)
    return kahan_add(t, _nt(wt, wt)), e + jnp.sum(xb * xb)


power_update = jax.jit(_power_update)
power_update.__doc__ = """Power-pass step: ``(Z, comp) += X_b (X_bᵀ Q)``; ``Z`` ``(n, l)``."""
project_update = jax.jit(_project_update)
project_update.__doc__ = """Ritz-pass step: ``T += (X_bᵀQ)ᵀ(X_bᵀQ)``, ``energy += ‖X_b‖²``."""


def power_init(n: int, width: int):
    """Zero ``(Z, comp)`` for :func:`power_update`."""
    z = jnp.zeros((n, width), jnp.float32)
    return z, z


def project_init(width: int):
    """Zero ``((T, comp), energy)`` for :func:`project_update`."""
    t = jnp.zeros((width, width), jnp.float32)
    return (t, t), jnp.zeros((), jnp.float32)


@jax.jit
def orthonormalise(z: Float[ArrayLike, "n l"]) -> Float[ArrayLike, "n l"]:
    """Orthonormal basis of ``span(z)`` (reduced QR)."""
    return jnp.linalg.qr(z)[0]


def start_basis(key: PRNGKeyArray, n: int, width: int) -> Float[ArrayLike, "n l"]:
    """Orthonormalised ``n×l`` Gaussian test matrix ``G`` (the only random draw)."""
    return orthonormalise(jax.random.normal(key, (n, width), jnp.float32))


def ritz(q: Float[ArrayLike, "n l"], t, energy, n_pixels: int, rank: int) -> POD:
    """Rayleigh–Ritz: ``POD`` of rank ``rank`` from the basis ``Q`` and ``T = Qᵀ X Xᵀ Q``
    (an ``(l, l)`` array or a :func:`project_update` ``(sum, compensation)`` pair).

    The ``l×l`` eigenproblem runs in float64 LAPACK, like the snapshots' ``n×n`` one: a float32
    ``eigh`` of ``T`` limits the smaller σ to ~ε·λ₁/λ_i (measured: 4e-7 vs 1.5e-7 at q = 4)."""
    if isinstance(t, tuple):  # Kahan pair: sum − compensation
        t = np.asarray(t[0], np.float64) - np.asarray(t[1], np.float64)
    t = np.asarray(t, np.float64)
    lam, w = np.linalg.eigh(0.5 * (t + t.T))
    lam, w = lam[::-1][:rank], w[:, ::-1][:, :rank]
    u = np.asarray(q, np.float64) @ w
    u = u * np.where(u.sum(axis=0) < 0, -1.0, 1.0)[None, :]
    sigma = np.sqrt(np.maximum(lam, 0.0))
    return POD(
        jnp.asarray(sigma, jnp.float32),
        jnp.asarray(u, jnp.float32),
        jnp.asarray(energy, jnp.float32),
        int(n_pixels),
        "rsvd",
    )


def sketch_width(rank: int, oversample: int, n: int) -> int:
    """Columns ``l`` of the sketch: ``min(rank + oversample, n)``; checks ``rank``."""
    if not 1 <= rank <= n:
        raise ValueError(f"rank must be in [1, n_frames={n}], got {rank}; ask for fewer modes")
    if oversample < 0:
        raise ValueError(f"oversample must be ≥ 0, got {oversample}")
    return min(rank + oversample, n)


@eqx.filter_jit
def _passes(x, key, width: int, power_iters: int, block_size: int | None):
    """The ``power_iters + 2`` passes: (basis ``Q``, ``(T, compensation)``, ``‖X‖²``)."""
    n = x.shape[0]

    def power(_, q):
        z, _ = fold_blocks(
            lambda acc, xb: _power_update(acc, xb, q), power_init(n, width), x, block_size
        )
        return orthonormalise(z)

    q = jax.lax.fori_loop(0, power_iters + 1, power, start_basis(key, n, width))
    t, energy = fold_blocks(
        lambda acc, xb: _project_update(acc, xb, q), project_init(width), x, block_size
    )
    return q, t, energy


def rsvd(
    x: Float[ArrayLike, "n p"],
    rank: int,
    key: PRNGKeyArray,
    *,
    oversample: int = 10,
    power_iters: int = 2,
    block_size: int | None = None,
) -> POD:
    """Top-``rank`` POD of ``X`` ``(n_frames, n_pixels)`` by randomized SVD in ``power_iters + 2``
    passes over the data (``block_size`` pixels per block; None: whole-matrix products). The
    passes are jitted; the small Ritz eigenproblem runs in float64 (:func:`ritz`)."""
    x = jnp.asarray(x)
    check_matrix(x)
    width = sketch_width(rank, oversample, x.shape[0])
    q, t, energy = _passes(x, key, width, power_iters, block_size)
    return ritz(q, t, energy, x.shape[1], rank)
