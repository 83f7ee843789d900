"""The covariance of a particle's patch fit from its Jacobian and residual: pixel noise only,
or cluster-robust over the views (CR1, or the leverage-corrected jackknife CR3), optionally
scaled by the fit's reduced χ², or the unmodelled-particle model (``_neighbours.py``)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

# ``covariance`` kinds (``LocateSettings.covariance``): "views" is CR1 × max(χ²_ν, 1) (the χ²
# applied by the callers), "sandwich" CR1 alone, "cr3" the jackknife, "noise" s² (JᵀJ)⁻¹,
# "neighbours" ``_neighbours.neighbour_covariance``
SANDWICHES = ("views", "sandwich", "cr3")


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
    noise only; ``"views"`` / ``"sandwich"``: the cluster-robust (CR1) sandwich
    ``A⁻¹ (Σ_k g_k g_kᵀ) A⁻¹ · K/(K − P)`` with ``A = JᵀJ`` and ``g_k = J_kᵀ r_k`` the score
    of view ``k`` (``K``: views holding the patch), which also holds what is correlated within
    a view — model mismatch (blur, calibration, lenslet quantisation) — and equals the first
    under pure pixel noise on average; ``"cr3"``: the jackknife over views (CR3), each score
    taken at the fit without its view, ``g̃_k = (I − A_k A⁻¹)⁻¹ g_k`` (``A_k = J_kᵀ J_k``:
    ``J_kᵀ (I − H_kk)⁻¹ r_k`` by the push-through identity), times ``(K − 1)/K``."""
    n_p = jac.shape[1]
    pin = jnp.zeros(n_p, jnp.float32) if pin is None else pin
    p = n_p - jnp.sum(pin)
    a_inv = jnp.linalg.inv(jac.T @ jac + jnp.diag(pin))
    if kind == "noise":
        m = jnp.sum(mask)
        return a_inv * jnp.sum(r**2) / jnp.maximum(m - p, 1.0)
    k = mask.shape[0]
    jk = jac.reshape(k, -1, n_p)
    g = jnp.einsum("kwp,kw->kp", jk, r.reshape(k, -1))  # (K, P) scores
    n = jnp.sum(jnp.any(mask > 0, axis=1))
    if kind == "cr3":
        lev = jnp.eye(n_p)[None] - jnp.einsum("kwp,kwq,qr->kpr", jk, jk, a_inv)  # I − A_k A⁻¹
        g = jnp.linalg.solve(lev, g[:, :, None])[:, :, 0]
        b = g.T @ g * (n - 1.0) / jnp.maximum(n, 1.0)
    else:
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
    kind: str = "views",
) -> Float[ArrayLike, ""]:
    """Factor ``max(χ²_ν, 1)`` on a fit's covariance of ``kind`` ``"views"``, ``χ²_ν = rss /
    (noise² · dof)``: the reduced χ² of its residual sum of squares ``rss`` (view units²) over
    ``dof`` = pixels − fitted parameters against the pixel ``noise`` σ; above 1 the residual
    carries model error (a neighbour's leftover light, blur mismatch) the Jacobian does not
    see. 1 for the other kinds, which hold the residual as they are."""
    if kind != "views":
        return jnp.float32(1.0)
    chi2 = rss / jnp.maximum(noise**2 * jnp.maximum(dof, 1.0), 1e-30)
    return jnp.maximum(chi2, 1.0)
