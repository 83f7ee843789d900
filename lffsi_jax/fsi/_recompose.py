"""Surface and flow on common coordinates: surface heights at the flow's (x, y), flow masked
behind the surface, motion envelope, time traces (the surface velocity is
``structure.surface_velocity``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Bool, Float

from lffsi_jax._types import FloatLike


def _frac_index(
    axis: Float[ArrayLike, " n"], q: Float[ArrayLike, "..."]
) -> Float[ArrayLike, "..."]:
    """Fractional index of ``q`` on a uniform, increasing ``axis``."""
    step = jnp.where(axis.shape[0] > 1, axis[-1] - axis[0], 1.0) / max(axis.shape[0] - 1, 1)
    return (q - axis[0]) / step


@jax.jit
def height_at(
    height: Float[ArrayLike, "ny nx"],
    xs: Float[ArrayLike, " nx"],
    ys: Float[ArrayLike, " ny"],
    xq: Float[ArrayLike, " mx"],
    yq: Float[ArrayLike, " my"],
) -> Float[ArrayLike, "my mx"]:
    """Surface height (mm) bilinearly interpolated from its grid (``xs``, ``ys``, mm, uniform) to
    the grid ``xq`` × ``yq`` (mm). NaN where the surface is unknown or outside its grid."""
    iy, ix = jnp.meshgrid(_frac_index(ys, yq), _frac_index(xs, xq), indexing="ij")
    inside = (
        (ix >= -1e-6)
        & (ix <= xs.shape[0] - 1 + 1e-6)
        & (iy >= -1e-6)
        & (iy <= ys.shape[0] - 1 + 1e-6)
    )
    h = jax.scipy.ndimage.map_coordinates(height, [iy, ix], order=1, mode="nearest")
    return jnp.where(inside, h, jnp.nan)


@jax.jit
def mask_behind(
    velocity: Float[ArrayLike, "nz ny nx 3"],
    z: Float[ArrayLike, " _nz"],  # length validated, with a message
    height: Float[ArrayLike, "ny nx"],
) -> tuple[Float[ArrayLike, "nz ny nx 3"], Bool[ArrayLike, "nz ny nx"]]:
    """Mask the flow behind the surface: vectors with z beyond the surface height at their
    (x, y) (``height`` on the flow's (y, x) grid, mm; NaN = no surface there) become NaN.

    Returns the masked velocity and ``fluid`` (True where the vector is kept)."""
    if velocity.ndim != 4 or velocity.shape[:3] != (z.shape[0], *height.shape):
        raise ValueError(
            f"velocity {velocity.shape} must be (nz, ny, nx, 3) with nz = len(z) = {z.shape[0]} "
            f"and (ny, nx) = height.shape = {height.shape}; interpolate with height_at first"
        )
    behind = (z[:, None, None] > height[None]) & jnp.isfinite(height)[None]
    return jnp.where(behind[..., None], jnp.nan, velocity), ~behind


@jax.jit
def envelope(
    heights: Float[ArrayLike, "T ..."],
) -> tuple[Float[ArrayLike, "..."], Float[ArrayLike, "..."], Float[ArrayLike, "..."]]:
    """Envelope of the surface motion over time: (lower, upper, mean) height, NaN-aware (mm)."""
    return jnp.nanmin(heights, axis=0), jnp.nanmax(heights, axis=0), jnp.nanmean(heights, axis=0)


def time_trace(
    heights: Float[ArrayLike, "T ny nx"],
    xs: Float[ArrayLike, " nx"],
    ys: Float[ArrayLike, " ny"],
    x_over_l: FloatLike,
    *,
    x_le: FloatLike,
    length: FloatLike,
    y: FloatLike = 0.0,
) -> Float[ArrayLike, " T"]:
    """Height time trace (mm) at chordwise position ``x/L`` (x = ``x_le`` + ``x_over_l``·``length``,
    mm) and span position ``y`` (mm), bilinear in (x, y)."""
    x = jnp.asarray([x_le + x_over_l * length], jnp.float32)
    yq = jnp.asarray([y], jnp.float32)
    return jax.vmap(lambda h: height_at(h, xs, ys, x, yq)[0, 0])(heights)
