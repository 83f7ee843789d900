"""The covariance of a particle's patch fit from its Jacobian and residual: pixel noise only,
or cluster-robust over the views (what a fit on real views needs: model mismatch is correlated
within a view)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import ArrayLike, Float


def covariance(
    jac: Float[ArrayLike, "m P"],
    r: Float[ArrayLike, " m"],
    mask: Float[ArrayLike, "K W2"],
    kind: str,
    pin: Float[ArrayLike, " P"] | None = None,
) -> Float[ArrayLike, "P P"]:
    """Parameter covariance from the Jacobian ``jac`` and residual ``r`` of a patch fit (``m =
    K·W²`` pixels, view by view, ``mask`` 1 inside the views; ``P`` parameters, ``pin`` 1 for
    those not fitted, whose zero columns are pinned and not counted): ``"noise"``:
    ``(JᵀJ)⁻¹ s²`` with ``s²`` the residual variance (``m − P`` degrees of freedom) — pixel
    noise only; ``"views"``: the
    cluster-robust sandwich ``A⁻¹ (Σ_k g_k g_kᵀ) A⁻¹ · K/(K − P)`` with ``A = JᵀJ`` and
    ``g_k = J_kᵀ r_k`` the score of view ``k`` (``K``: views holding the patch), which also holds
    what is correlated within a view — model mismatch (blur, calibration, lenslet
    quantisation) and the other particles' leftover light — and equals the first under pure
    pixel noise on average."""
    n_p = jac.shape[1]
    pin = jnp.zeros(n_p, jnp.float32) if pin is None else pin
    p = n_p - jnp.sum(pin)
    a_inv = jnp.linalg.inv(jac.T @ jac + jnp.diag(pin))
    if kind == "noise":
        m = jnp.sum(mask)
        return a_inv * jnp.sum(r**2) / jnp.maximum(m - p, 1.0)
    k = mask.shape[0]
    g = jnp.einsum("kwp,kw->kp", jac.reshape(k, -1, n_p), r.reshape(k, -1))  # (K, P) scores
    n = jnp.sum(jnp.any(mask > 0, axis=1))
    b = g.T @ g * n / jnp.maximum(n - p, 1.0)
    return a_inv @ b @ a_inv


def noise_level(residual: Float[ArrayLike, "K T S"]) -> Float[ArrayLike, ""]:
    """Pixel noise σ of a frame, view units: 1.4826 × the median absolute deviation of its
    residual views ``(K, n_t, n_s)`` (measured minus all fitted particles) — robust to the
    pixels near particles, where the residual also holds model error, while they are fewer
    than half."""
    r = jnp.ravel(residual)
    return 1.4826 * jnp.median(jnp.abs(r - jnp.median(r)))


def chi2_scale(
    rss: Float[ArrayLike, ""],
    dof: Float[ArrayLike, ""],
    noise: Float[ArrayLike, ""],
) -> Float[ArrayLike, ""]:
    """Factor ``max(χ²_ν, 1)`` on a fit's covariance, ``χ²_ν = rss / (noise² · dof)``: the
    reduced χ² of its residual sum of squares ``rss`` (view units²) over ``dof`` = pixels −
    fitted parameters against the pixel ``noise`` σ; above 1 the residual carries model error
    (a neighbour's leftover light, blur mismatch) the Jacobian does not see."""
    chi2 = rss / jnp.maximum(noise**2 * jnp.maximum(dof, 1.0), 1e-30)
    return jnp.maximum(chi2, 1.0)
