"""A frame's fitted particles (``ParticleFit``), the duplicate test, and the input checks of
``refine_particles``."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import ArrayLike, Bool, Float, Int

DUPLICATE_PX = 1.0  # two particles whose images lie closer than this in every view: one


class ParticleFit(eqx.Module):
    """Fitted particles of one frame.

    xyz: ``(N, 3)`` position, mm. intensity: ``(N,)`` integrated image intensity per view
    (view units × px²). sigma_px: ``(N,)`` image σ, view px. covariance: ``(N, 3, 3)`` of the
    position, mm². residual: ``(N,)`` RMS of the final patch residual, view units.
    support: ``(N,)`` number of views with measured light (the other particles removed) at the
    projection. valid: ``(N,)`` support in ≥ the required views, a fitted peak above the light
    floor, σ inside its range, no brighter duplicate, finite position and covariance.
    """

    xyz: Float[ArrayLike, "N 3"]
    intensity: Float[ArrayLike, " N"]
    sigma_px: Float[ArrayLike, " N"]
    covariance: Float[ArrayLike, "N 3 3"]
    residual: Float[ArrayLike, " N"]
    support: Int[ArrayLike, " N"]
    valid: Bool[ArrayLike, " N"]

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def std(self) -> Float[ArrayLike, "N 3"]:
        """1σ uncertainty of x, y, z, mm."""
        return jnp.sqrt(jnp.diagonal(self.covariance, axis1=-2, axis2=-1))


def duplicates(
    st: Float[ArrayLike, "N K 2"], brightness: Float[ArrayLike, " N"]
) -> Bool[ArrayLike, " N"]:
    """True for the dimmer of any two particles whose images lie within ``DUPLICATE_PX`` of each
    other in every view (the views cannot tell them apart: one particle seen twice, such as two
    maxima along one elongated MART particle); ties: the later one."""
    n = st.shape[0]
    idx = jnp.arange(n)

    def one(p):
        d = jnp.max(jnp.abs(st - st[p][None]), axis=(1, 2))  # (N,) largest offset over views, px
        brighter = (brightness > brightness[p]) | ((brightness == brightness[p]) & (idx < p))
        return jnp.any((d < DUPLICATE_PX) & brighter & (idx != p))

    return lax.map(one, idx)


def rows(groups: np.ndarray, n: int):
    """Number of colour groups (rows) holding a particle (index < ``n``), int32."""
    return jnp.asarray(int(np.sum(np.any(groups.reshape(len(groups), -1) < n, axis=1))), jnp.int32)


def checked(name, a, shape_desc, ok):
    a = np.asarray(a, np.float32)
    if not ok(a):
        raise ValueError(f"refine_particles: {name} must be {shape_desc}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"refine_particles: {name} holds NaN or inf values")
    return a
