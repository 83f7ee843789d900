"""Frame formation: surface + particles in one noise-free image (the sensor is ``_sensor``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float, PRNGKeyArray

from lffsi_jax._types import FloatLike
from lffsi_jax.optics import Camera, render_particles, render_surface


def visible_particles(surface, positions: Float[ArrayLike, "n 3"]) -> Float[ArrayLike, "n"]:
    """1 for particles in front of the surface (or off it), 0 for those hidden behind it."""
    if surface is None:
        return jnp.ones(positions.shape[0])
    behind = (positions[:, 2] > surface.height(positions[:, :2])) & surface.covers(positions[:, :2])
    return jnp.where(behind, 0.0, 1.0)


def render_components(
    camera: Camera,
    key: PRNGKeyArray,
    *,
    particles: Float[ArrayLike, "n 3"] | None = None,
    particle_counts: FloatLike = 20000.0,
    surface=None,
    surface_counts: FloatLike = 2000.0,
    rays_per_particle: int = 64,
    samples_per_pixel: int = 16,
    particle_diameter_mm: float = 0.0,
    kernel: str = "bilinear",
    particle_sampling: str = "stratified",
    surface_sampling: str = "quasi",
) -> tuple[Float[ArrayLike, "H W"], Float[ArrayLike, "H W"]]:
    """Noise-free particle image and surface image (sensor counts) of one frame.

    Particles hidden behind the surface are not drawn; a particle's total light is
    ``particle_counts``; surface radiance 1 maps to ``surface_counts``. The sampling patterns
    are ``render_particles``' ``sampling`` and ``render_surface``'s ``sampling``.
    """
    kp, ks = jax.random.split(key)
    shape = (camera.height_px, camera.width_px)
    p_img = jnp.zeros(shape)
    if particles is not None and particles.shape[0]:
        vis = visible_particles(surface, particles) * particle_counts
        p_img = render_particles(
            camera,
            particles,
            vis,
            kp,
            rays_per_particle=rays_per_particle,
            diameter_mm=particle_diameter_mm,
            kernel=kernel,
            sampling=particle_sampling,
        )
    s_img = jnp.zeros(shape)
    if surface is not None:
        s_img = surface_counts * render_surface(
            camera, surface, ks, samples_per_pixel=samples_per_pixel, sampling=surface_sampling
        )
    return p_img, s_img
