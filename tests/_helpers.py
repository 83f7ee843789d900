"""Shared test fixtures that are not pytest fixtures: small analytic scene objects."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp


class Blob(eqx.Module):
    """Gaussian spot texture (radiance 1 at the centre), mm."""

    centre: jax.Array
    sigma: float

    def __call__(self, xi):
        d = xi - jnp.reshape(self.centre, (1,) * (xi.ndim - 1) + (2,))
        return jnp.exp(-0.5 * jnp.sum(d * d, axis=-1) / self.sigma**2)
