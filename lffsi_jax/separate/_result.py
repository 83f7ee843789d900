"""The result of a POD: singular values, temporal modes and the energy they leave out."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float


class POD(eqx.Module):
    """Truncated or full POD of a snapshot matrix ``X`` ``(n_frames, n_pixels)`` (``X = U S Vᵀ``).

    ``sigma``: ``Float[ArrayLike, "r"]`` singular values, descending (intensity·√pixels units).
    ``temporal``: ``Float[ArrayLike, "n_frames r"]`` orthonormal temporal modes ``U``.
    ``energy``: scalar ``‖X‖_F²``, so ``1 - Σσ²/energy`` is the energy outside the ``r`` modes.
    ``n_pixels``: pixels per frame (static), needed by the random-matrix mode criterion.
    ``method``: ``"snapshots"`` or ``"rsvd"`` (static).
    """

    sigma: Float[ArrayLike, " r"]
    temporal: Float[ArrayLike, "n r"]
    energy: Float[ArrayLike, ""]
    n_pixels: int = eqx.field(static=True)
    method: str = eqx.field(static=True)

    @property
    def n_frames(self) -> int:
        return self.temporal.shape[0]

    @property
    def rank(self) -> int:
        return self.sigma.shape[0]

    def energy_fraction(self) -> Float[ArrayLike, " r"]:
        """Fraction of ``‖X‖_F²`` in each mode."""
        return self.sigma**2 / jnp.maximum(self.energy, jnp.finfo(self.sigma.dtype).tiny)

    def truncate(self, k: int) -> POD:
        """The first ``k`` modes (``k`` a Python int)."""
        if not 1 <= k <= self.rank:
            raise ValueError(f"truncate: k must be in [1, {self.rank}], got {k}")
        return POD(self.sigma[:k], self.temporal[:, :k], self.energy, self.n_pixels, self.method)
