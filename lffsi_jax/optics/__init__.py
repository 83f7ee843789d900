"""Differentiable plenoptic camera: lattices, ray-transfer optics, tracing and rendering."""

from lffsi_jax.optics import _rtm as rtm
from lffsi_jax.optics._camera import Camera
from lffsi_jax.optics._lattice import LATTICES, Lattice
from lffsi_jax.optics._presets import PRESETS, crop, crop_origin, imperx_b6620, phantom_veo4k
from lffsi_jax.optics._render import render_particles, render_surface, splat
from lffsi_jax.optics._sampling import disc_samples, quasi_random
from lffsi_jax.optics._trace import pixel_ray, project, ray_at, ray_through, trace

__all__ = [
    "LATTICES",
    "PRESETS",
    "Camera",
    "Lattice",
    "crop",
    "crop_origin",
    "disc_samples",
    "imperx_b6620",
    "phantom_veo4k",
    "pixel_ray",
    "project",
    "quasi_random",
    "ray_at",
    "ray_through",
    "render_particles",
    "render_surface",
    "rtm",
    "splat",
    "trace",
]
