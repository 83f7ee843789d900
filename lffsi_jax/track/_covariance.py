"""The covariance of a particle's patch fit from its Jacobian and residual: pixel noise only,
or cluster-robust over the views (what a fit on real views needs: model mismatch is correlated
within a view)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import ArrayLike, Float


def covariance(
    jac: Float[ArrayLike, "m 5"],
    r: Float[ArrayLike, " m"],
    mask: Float[ArrayLike, "K W2"],
    kind: str,
) -> Float[ArrayLike, "5 5"]:
    """Parameter covariance from the Jacobian ``jac`` and residual ``r`` of a patch fit (``m =
    K·W²`` pixels, ``mask`` 1 inside the views): ``"noise"``: ``(JᵀJ)⁻¹ s²`` with ``s²`` the
    residual variance (``m − 5`` degrees of freedom) — pixel noise only; ``"views"``: the
    cluster-robust sandwich ``A⁻¹ (Σ_k g_k g_kᵀ) A⁻¹ · K/(K − 5)`` with ``A = JᵀJ`` and
    ``g_k = J_kᵀ r_k`` the score of view ``k`` (``K``: views holding the patch), which also holds
    what is correlated within a view — model mismatch (blur, calibration, lenslet
    quantisation) and the other particles' leftover light — and equals the first under pure
    pixel noise on average."""
    a_inv = jnp.linalg.inv(jac.T @ jac)
    if kind == "noise":
        m = jnp.sum(mask)
        return a_inv * jnp.sum(r**2) / jnp.maximum(m - 5.0, 1.0)
    k = mask.shape[0]
    g = jnp.einsum("kwp,kw->kp", jac.reshape(k, -1, 5), r.reshape(k, -1))  # (K, 5) scores
    n = jnp.sum(jnp.any(mask > 0, axis=1))
    b = g.T @ g * n / jnp.maximum(n - 5.0, 1.0)
    return a_inv @ b @ a_inv
