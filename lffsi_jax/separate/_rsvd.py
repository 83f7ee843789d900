"""Randomized block Krylov SVD of a short-fat snapshot matrix, in passes.

For ``X`` ``(n_frames, n_pixels)`` with ``n ≪ p`` we work with ``A = X Xᵀ`` ``(n, n)``, never
formed. From an ``n×l`` Gaussian ``G`` (``l = rank + oversample``; nothing of size ``p`` is
random, so the result cannot depend on the pixel block size) each power pass forms
``Z_j = A Q_j = Σ_b X_b (X_bᵀ Q_j)`` and the next block ``Q_{j+1}`` is ``Z_j`` orthogonalised
against every block before it (twice, float64, on the host). After ``q + 1`` power passes
(``power_iters = q``) the basis ``K = [Q_0 … Q_{q+1}]`` ``(n, L)``, ``L = (q+2) l``, spans the
block Krylov space ``span{G, AG, …, A^{q+1}G}``. The last pass forms ``T = Kᵀ X Xᵀ K =
Σ_b W_bᵀ W_b`` (``W_b = X_bᵀ K``, with the top temporal mode split off: :func:`project_update`)
and ``‖X‖_F²``; the Rayleigh–Ritz step ``T = W Λ Wᵀ`` gives ``σ = √λ``, ``U = K W``. ``T`` is
a Gram matrix of ``X``-level products, not ``Kᵀ Z``: the ``Z_j`` carry errors ~ε·σ₁² that would
swamp a small ``σ_i²`` under a bright mean image. (Centring every pass instead, so that ``Kᵀ Z``
is exact enough and the last pass needs only the last block, makes fewer FLOPs but was 1.5×
slower: XLA:CPU writes each centred block out before its product.)

Cost: ``q + 2`` passes, each reading ``X`` once: ``q + 1`` power passes of ``4 n p l`` FLOPs and
the last of ``2 n p L + 2 p L²``; each block is read once per pass (both products of a pass use
the same block while it is in cache). HMT's power scheme with ``q`` iterations (Halko,
Martinsson & Tropp 2011) has as many passes, and its subspace ``span(A^{q+1}G)`` is one block of
``K``: the Ritz values over ``K`` are at least as close (Courant–Fischer), and block Krylov
converges with the square root of the spectral gap (Musco & Musco 2015). The passes run in
float32 (Kahan-compensated over blocks); the basis and the ``L×L`` eigenproblem in float64 (a
float32 one would cap the small σ).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float, PRNGKeyArray
from threadpoolctl import ThreadpoolController

from lffsi_jax.separate._blocks import check_matrix, fold_blocks, kahan_add
from lffsi_jax.separate._result import POD

_DEFLATE = 1e-10  # a new direction under this × ‖Z‖ is float64 rounding: the basis is complete
_BLAS = ThreadpoolController()


def _one_blas_thread(method):
    """Run a small host step with one BLAS thread: OpenBLAS's workers spin for a while after a
    threaded call and slowed the next XLA pass, which needs both cores (measured 0.15 s against
    0.09 s for a 500 × 262 144 power pass)."""

    @functools.wraps(method)
    def wrapped(*args, **kwargs):
        with _BLAS.limit(limits=1, user_api="blas"):
            return method(*args, **kwargs)

    return wrapped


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


def _project_update(acc, xb, k, u):
    (t, v, s), e = acc
    xb = xb.astype(jnp.float32)
    r = u @ xb
    wt = _wt(xb - u[:, None] * r[None, :], k)
    return (kahan_add(t, _nt(wt, wt)), kahan_add(v, wt @ r), kahan_add(s, jnp.sum(r * r))), (
        e + jnp.sum(xb * xb)
    )


power_update = jax.jit(_power_update)
power_update.__doc__ = """Power-pass step: ``(Z, comp) += X_b (X_bᵀ Q)``; ``Z`` ``(n, l)``."""
project_update = jax.jit(_project_update)
project_update.__doc__ = """Last-pass step of ``T = Kᵀ X Xᵀ K`` with the dominant temporal mode
``u`` ``(n,)`` split off: ``r_b = uᵀ X_b``, ``W_bᵀ = Kᵀ(X_b - u r_bᵀ)``, ``(A, v, s) += (W_bᵀ W_b,
W_bᵀ r_b, ‖r_b‖²)``; ``energy += ‖X_b‖²`` (:meth:`Krylov.ritz` assembles ``T``)."""


def power_init(n: int, width: int):
    """Zero ``(Z, comp)`` for :func:`power_update`."""
    z = jnp.zeros((n, width), jnp.float32)
    return z, z


def project_init(width: int):
    """Zero ``(((A, c), (v, c), (s, c)), energy)`` for :func:`project_update` (``width`` =
    columns of ``K``)."""
    t, v, s = (jnp.zeros(shape, jnp.float32) for shape in ((width, width), (width,), ()))
    return ((t, t), (v, v), (s, s)), s


def _total(acc) -> np.ndarray:
    """float64 value of a Kahan ``(sum, compensation)`` pair (or of a plain array)."""
    if isinstance(acc, tuple):
        return np.asarray(np.asarray(acc[0], np.float64) - np.asarray(acc[1], np.float64))
    return np.asarray(acc, np.float64)


class Krylov:
    """Host side of the passes: the float64 basis blocks ``Q_j``. :meth:`basis` is the block
    the next power pass multiplies, :meth:`add` takes that pass's ``Z = A Q``, :meth:`full` is
    ``K`` for the last pass and :meth:`ritz` takes its ``Kᵀ A K`` and ``‖X‖²``."""

    def __init__(self, key: PRNGKeyArray, n: int, width: int):
        self.blocks: list[np.ndarray] = []
        self.products: list[np.ndarray] = []
        g = jax.random.normal(key, (n, width), jnp.float32)
        self._next = self._orthogonalise(np.asarray(g, np.float64))

    def basis(self) -> Float[ArrayLike, "n l"]:
        """The next block ``Q`` ``(n, l)``, float32, orthonormal to every block before it."""
        return jnp.asarray(self._next, jnp.float32)

    def add(self, z) -> None:
        """Take ``Z = A Q`` ``(n, l)`` (array or Kahan pair) of :meth:`basis`; the next block is
        ``Z`` orthogonalised against all blocks so far."""
        self.blocks.append(self._next)
        self.products.append(_total(z))
        self._next = self._orthogonalise(self.products[-1])

    def full(self) -> Float[ArrayLike, "n L"]:
        """``K = [Q_0 … Q_j, basis()]`` ``(n, L)``, float32, without deflated columns
        (``L ≤ n``): the last pass's basis."""
        return jnp.asarray(self._k().astype(np.float32))

    @_one_blas_thread
    def dominant(self) -> Float[ArrayLike, " n"]:
        """Unit estimate ``u`` ``(n,)``, float32, of the top temporal mode: the top Ritz vector of
        the blocks multiplied so far (``Qᵀ Z``: exact enough to point, not to measure σ)."""
        k = np.concatenate(self.blocks, axis=1)
        t = k.T @ np.concatenate(self.products, axis=1)
        _, y = np.linalg.eigh(0.5 * (t + t.T))
        u = k @ y[:, -1]
        return jnp.asarray((u / np.linalg.norm(u)).astype(np.float32))

    def _k(self) -> np.ndarray:
        """``K`` as the passes see it (float32 values), in float64, without deflated columns."""
        k = np.concatenate([*self.blocks, self._next], axis=1).astype(np.float32)
        return k[:, np.any(k != 0, axis=0)].astype(np.float64)

    @_one_blas_thread
    def _orthogonalise(self, z: np.ndarray) -> np.ndarray:
        """Orthonormal basis of ``z``'s part outside the blocks so far (block Gram–Schmidt, twice);
        directions left only by rounding (a complete basis) become zero columns, so the shapes
        stay static."""
        scale = np.linalg.norm(z, 2)
        if self.blocks:
            k = np.concatenate(self.blocks, axis=1)
            for _ in range(2):
                z = z - k @ (k.T @ z)
        u, s, _ = np.linalg.svd(z, full_matrices=False)
        return u * (s > _DEFLATE * scale)[None, :]

    @_one_blas_thread
    def ritz(self, parts, energy, u, n_pixels: int, rank: int) -> POD:
        """Rayleigh–Ritz over :meth:`full`: ``POD`` of rank ``rank`` from the last pass's
        :func:`project_update` sums, ``‖X‖_F²`` and its mode ``u`` (:meth:`dominant`).
        ``X_b = u r_bᵀ + X''_b`` exactly, so with ``c = Kᵀu``: ``T = A + v cᵀ + c vᵀ + s c cᵀ``
        (float64). Split so, the products' rounding is at the scale of the other modes; whole, a
        bright mean image's ~ε·σ₁ errors in ``Kᵀ X`` add coherently over the pixels (measured: 1 %
        on σ₅ at σ₁/σ₅ = 2400). ``u`` is a Ritz vector, so ``c`` is near a unit vector and the
        float32 error of ``s ≈ σ₁²`` stays on ``σ₁`` (splitting off the temporal mean instead
        leaked it into the small σ where the mean is not a mode: 4e-6 against 3e-8)."""
        k = self._k()
        a, v, s = (_total(part) for part in parts)
        c = k.T @ np.asarray(u, np.float64)
        t = a + np.outer(v, c) + np.outer(c, v) + float(s) * np.outer(c, c)
        lam, w = np.linalg.eigh(0.5 * (t + t.T))
        lam, w = lam[::-1][:rank], w[:, ::-1][:, :rank]
        modes = k @ w
        modes = modes * np.where(modes.sum(axis=0) < 0, -1.0, 1.0)[None, :]
        sigma = np.sqrt(np.maximum(lam, 0.0))
        return POD(
            jnp.asarray(sigma, jnp.float32),
            jnp.asarray(modes, jnp.float32),
            jnp.asarray(energy, jnp.float32),
            int(n_pixels),
            "rsvd",
        )


def sketch_width(rank: int, oversample: int, n: int) -> int:
    """Columns ``l`` of each block: ``min(rank + oversample, n)``; checks ``rank``."""
    if not 1 <= rank <= n:
        raise ValueError(f"rank must be in [1, n_frames={n}], got {rank}; ask for fewer modes")
    if oversample < 0:
        raise ValueError(f"oversample must be ≥ 0, got {oversample}")
    return min(rank + oversample, n)


def krylov_pod(
    power_pass, project_pass, key, n: int, width: int, power_iters: int, n_pixels: int, rank: int
) -> POD:
    """The passes of :func:`rsvd` over any source of blocks: ``power_pass(it, Q)`` returns the
    :func:`power_update` sums of pass ``it`` for the block ``Q``, ``project_pass(K, u)`` the
    :func:`project_update` sums and ``‖X‖²`` (in memory: :func:`rsvd`; streamed: ``pod_stream``)."""
    krylov = Krylov(key, n, width)
    for it in range(power_iters + 1):
        krylov.add(power_pass(it, krylov.basis()))
    u = krylov.dominant()
    t, energy = project_pass(krylov.full(), u)
    return krylov.ritz(t, energy, u, n_pixels, rank)


@eqx.filter_jit
def _power_pass(x, q, block_size: int | None):
    """``(Z, compensation)``, ``Z = X Xᵀ Q``, over column blocks of ``x``."""
    init = power_init(x.shape[0], q.shape[1])
    return fold_blocks(lambda acc, xb: _power_update(acc, xb, q), init, x, block_size)


@eqx.filter_jit
def _project_pass(x, k, u, block_size: int | None):
    """:func:`project_update` sums and ``‖X‖²`` over column blocks of ``x``."""
    init = project_init(k.shape[1])
    return fold_blocks(lambda acc, xb: _project_update(acc, xb, k, u), init, x, block_size)


def rsvd(
    x: Float[ArrayLike, "n p"],
    rank: int,
    key: PRNGKeyArray,
    *,
    oversample: int = 5,
    power_iters: int = 1,
    block_size: int | None = 8192,
) -> POD:
    """Top-``rank`` POD of ``X`` ``(n_frames, n_pixels)`` by randomized block Krylov SVD in
    ``power_iters + 2`` passes over the data (``block_size`` pixels per block; None:
    whole-matrix products). Each pass is one jitted program; the basis and the Ritz
    eigenproblem are float64 on the host (:class:`Krylov`)."""
    x = jnp.asarray(x)
    check_matrix(x)
    if power_iters < 0:
        raise ValueError(f"power_iters must be ≥ 0, got {power_iters}")
    n, p = x.shape
    return krylov_pod(
        lambda it, q: _power_pass(x, q, block_size),
        lambda k, u: _project_pass(x, k, u, block_size),
        key,
        n,
        sketch_width(rank, oversample, n),
        power_iters,
        p,
        rank,
    )
