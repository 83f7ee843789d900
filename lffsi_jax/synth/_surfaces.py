"""Textured surfaces for the backward renderer: flat plates (any depth and tilt) and a
fluttering flag (travelling-wave deflection). Each surface gives its height z(x, y)
(world mm), ray intersection and radiance for ``optics.render_surface``.

The ``*_xy`` methods take separate x, y components (elementwise over any shape; this is
what the renderer calls); the others are the same maps on packed (..., 2) vectors.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Bool, Float


class _HeightSurface(eqx.Module):
    """Base: a height field z = height(x, y) with a texture in surface coordinates."""

    newton_steps: ClassVar[int] = 8  # fixed Newton iterations of the ray intersection

    def height_xy(self, x, y):
        raise NotImplementedError

    def surface_coords_xy(self, x, y):
        raise NotImplementedError

    def covers_xy(self, x, y):
        return jnp.ones(jnp.shape(x), dtype=bool)

    def intersect_xy(self, x0, y0, tx, ty):
        """Depth where world rays (x0, y0, tx, ty) meet the surface (Newton), and a hit flag."""

        def g(z):
            return z - self.height_xy(x0 + tx * z, y0 + ty * z)

        def step(_, z):
            val, slope = jax.jvp(g, (z,), (jnp.ones_like(z),))
            return z - val / slope

        z = jax.lax.fori_loop(0, self.newton_steps, step, self.height_xy(x0, y0))
        return z, self.covers_xy(x0 + tx * z, y0 + ty * z) & (jnp.abs(g(z)) < 1e-3)

    def radiance_xy(self, x, y):
        """Radiance of the surface point above (x, y)."""
        xi, eta = self.surface_coords_xy(x, y)
        value_xy = getattr(self.texture, "value_xy", None)
        if value_xy is not None:
            return value_xy(xi, eta)
        return self.texture(jnp.stack([xi, eta], axis=-1))

    # ---- vector API ------------------------------------------------------------------------
    def height(self, xy: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "..."]:
        return self.height_xy(xy[..., 0], xy[..., 1])

    def surface_coords(self, xy: Float[ArrayLike, "... 2"]) -> Float[ArrayLike, "... 2"]:
        return jnp.stack(self.surface_coords_xy(xy[..., 0], xy[..., 1]), axis=-1)

    def covers(self, xy: Float[ArrayLike, "... 2"]) -> Bool[ArrayLike, "..."]:
        return self.covers_xy(xy[..., 0], xy[..., 1])

    def intersect(
        self, ray: Float[ArrayLike, "4"]
    ) -> tuple[Float[ArrayLike, ""], Bool[ArrayLike, ""]]:
        """Depth where the world ray (x0, y0, tx, ty) meets the surface, and a hit flag."""
        return self.intersect_xy(ray[0], ray[1], ray[2], ray[3])

    def radiance(self, ray: Float[ArrayLike, "4"], z: Float[ArrayLike, ""]) -> Float[ArrayLike, ""]:
        return self.radiance_xy(ray[0] + ray[2] * z, ray[1] + ray[3] * z)


class Plate(_HeightSurface):
    """Flat plate through (0, 0, z0), tilted by ``tilt_deg`` about the y axis (z grows with x)
    and ``tilt_y_deg`` about the x axis. The texture moves rigidly with the plate.

    Attributes:
        z0: depth of the plate on the optical axis, mm.
        tilt, tilt_y: tilt angles, rad.
        half_size: half extent of the plate in surface coordinates, mm (inf = unbounded).
        texture: callable (…, 2) → (…) radiance at surface coordinates (mm), optionally with a
            component form ``value_xy(xi, eta)``.
    """

    newton_steps: ClassVar[int] = 2  # the height is linear: one step is exact, one more polishes

    z0: Float[ArrayLike, ""]
    tilt: Float[ArrayLike, ""]
    tilt_y: Float[ArrayLike, ""]
    half_size: Float[ArrayLike, ""]
    texture: eqx.Module

    def __init__(self, z0, texture, *, tilt_deg=0.0, tilt_y_deg=0.0, half_size=jnp.inf):
        self.z0 = jnp.asarray(z0, dtype=float)
        self.tilt = jnp.deg2rad(jnp.asarray(tilt_deg, dtype=float))
        self.tilt_y = jnp.deg2rad(jnp.asarray(tilt_y_deg, dtype=float))
        self.half_size = jnp.asarray(half_size, dtype=float)
        self.texture = texture

    def height_xy(self, x, y):
        return self.z0 + x * jnp.tan(self.tilt) + y * jnp.tan(self.tilt_y)

    def surface_coords_xy(self, x, y):
        return x / jnp.cos(self.tilt), y / jnp.cos(self.tilt_y)

    def covers_xy(self, x, y):
        xi, eta = self.surface_coords_xy(x, y)
        return (jnp.abs(xi) <= self.half_size) & (jnp.abs(eta) <= self.half_size)


class Flag(_HeightSurface):
    """Fluttering flag clamped at x = ``x_le``: deflection
    w(x, t) = amplitude·((x − x_le)/L)²·sin(k(x − x_le) − 2πf·t) for x_le ≤ x ≤ x_le + L,
    |y − y_c| ≤ width/2, around the mean depth ``z0``.

    Attributes (mm, s, Hz): z0, x_le, length L, y_c, width, amplitude (tip), wavelength,
    frequency, time.
    """

    z0: Float[ArrayLike, ""]
    x_le: Float[ArrayLike, ""]
    length: Float[ArrayLike, ""]
    y_c: Float[ArrayLike, ""]
    width: Float[ArrayLike, ""]
    amplitude: Float[ArrayLike, ""]
    wavelength: Float[ArrayLike, ""]
    frequency: Float[ArrayLike, ""]
    time: Float[ArrayLike, ""]
    texture: eqx.Module

    def __init__(
        self,
        z0,
        texture,
        *,
        x_le=-22.0,
        length=44.5,
        y_c=0.0,
        width=38.1,
        amplitude=2.5,
        wavelength=60.0,
        frequency=12.5,
        time=0.0,
    ):
        f = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
        self.z0, self.x_le, self.length, self.y_c, self.width = (
            f(z0),
            f(x_le),
            f(length),
            f(y_c),
            f(width),
        )
        self.amplitude, self.wavelength, self.frequency, self.time = (
            f(amplitude),
            f(wavelength),
            f(frequency),
            f(time),
        )
        self.texture = texture

    def height_xy(self, x, y):
        xr = jnp.clip(x - self.x_le, 0.0, self.length)
        phase = 2 * jnp.pi * (xr / self.wavelength - self.frequency * self.time)
        return self.z0 + self.amplitude * (xr / self.length) ** 2 * jnp.sin(phase)

    def surface_coords_xy(self, x, y):
        return x, y

    def covers_xy(self, x, y):
        xr = x - self.x_le
        return (xr >= 0) & (xr <= self.length) & (jnp.abs(y - self.y_c) <= 0.5 * self.width)


def plate_normal(plate: Plate) -> Float[ArrayLike, "3"]:
    """Unit normal of a plate (pointing towards the camera, −z)."""
    n = jnp.stack([jnp.tan(plate.tilt), jnp.tan(plate.tilt_y), -jnp.ones_like(plate.tilt)])
    return n / jnp.linalg.norm(n)
