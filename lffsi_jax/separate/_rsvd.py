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
the Ritz pass of ``2 n p l + 2 p l²``. Accuracy in float32:
``T`` is a Gram of ``W`` whose columns already have the large modes removed, so ``σ_i`` has relative
error ~ ε·σ₁/σ_i (the snapshot method's is ~ ε·(σ₁/σ_i)²).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float, PRNGKeyArray

from lffsi_jax.separate._blocks import check_matrix, fold_blocks, kahan_add
from lffsi_jax.separate._result import POD


def _wt(xb, q):
    return jax.lax.dot_general(xb, q, (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32)


def _power_update(acc, xb, q):
    xb = xb.astype(jnp.float32)
    return kahan_add(acc, jnp.dot(xb, _wt(xb, q), preferred_element_type=jnp.float32))


def _project_update(acc, xb, q):
    t, e = acc
    xb = xb.astype(jnp.float32)
    w = _wt(xb, q)
    tb = jax.lax.dot_general(w, w, (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32)
    return kahan_add(t, tb), e + jnp.sum(xb * xb)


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


@eqx.filter_jit
def ritz(
    q: Float[ArrayLike, "n l"], t: Float[ArrayLike, "l l"], energy, n_pixels: int, rank: int
) -> POD:
    """Rayleigh–Ritz: ``POD`` of rank ``rank`` from the basis ``Q`` and ``T = Qᵀ X Xᵀ Q``."""
    lam, w = jnp.linalg.eigh(0.5 * (t + t.T))
    lam, w = lam[::-1][:rank], w[:, ::-1][:, :rank]
    u = q @ w
    sign = jnp.where(jnp.sum(u, axis=0) < 0, -1.0, 1.0).astype(u.dtype)
    return POD(jnp.sqrt(jnp.maximum(lam, 0.0)), u * sign[None, :], energy, n_pixels, "rsvd")


def sketch_width(rank: int, oversample: int, n: int) -> int:
    """Columns ``l`` of the sketch: ``min(rank + oversample, n)``; checks ``rank``."""
    if not 1 <= rank <= n:
        raise ValueError(f"rank must be in [1, n_frames={n}], got {rank}; ask for fewer modes")
    if oversample < 0:
        raise ValueError(f"oversample must be ≥ 0, got {oversample}")
    return min(rank + oversample, n)


@eqx.filter_jit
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
    passes over the data (``block_size`` pixels per block; None: whole-matrix products)."""
    check_matrix(x)
    n = x.shape[0]
    width = sketch_width(rank, oversample, n)

    def power(_, q):
        z, _ = fold_blocks(
            lambda acc, xb: _power_update(acc, xb, q), power_init(n, width), x, block_size
        )
        return orthonormalise(z)

    q = jax.lax.fori_loop(0, power_iters + 1, power, start_basis(key, n, width))
    (t, _), energy = fold_blocks(
        lambda acc, xb: _project_update(acc, xb, q), project_init(width), x, block_size
    )
    return ritz(q, t, energy, x.shape[1], rank)
