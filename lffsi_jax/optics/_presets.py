"""The paper's cameras, and cropping to a sub-array of lenslets."""

from __future__ import annotations

import math

import jax.numpy as jnp

from lffsi_jax._types import FloatLike
from lffsi_jax.optics._camera import Camera
from lffsi_jax.optics._lattice import Lattice


def _full_lattice(kind, pitch, width_mm, height_mm, scale):
    """Largest centred lattice whose microimages fit a sensor of the given size."""
    row = pitch * (math.sqrt(3) / 2 if kind == "hexagonal" else 1.0)
    extra = 0.5 if kind == "hexagonal" else 0.0
    n_s = int(math.floor(width_mm / (pitch * scale) - extra))
    n_t = int(math.floor(height_mm / (row * scale)))
    return n_s, n_t


def imperx_b6620(lattice: str = "rectangular") -> Camera:
    """Table 1 synthetic camera: Imperx B6620 (6600×4400, 5.5 µm), 0.077 mm / 0.308 mm
    microlenses, 85 mm main lens at M = −0.5, f-number matched."""
    f_main, mag, pitch, f_ml, pp, w, h = 85.0, -0.5, 0.077, 0.308, 0.0055, 6600, 4400
    s_i = f_main * (1 - mag)
    n_s, n_t = _full_lattice(lattice, pitch, w * pp, h * pp, (s_i + f_ml) / s_i)
    return Camera(f_main, mag, Lattice(lattice, n_s, n_t, pitch), f_ml, pp, w, h, bit_depth=12)


def phantom_veo4k(magnification: FloatLike = -0.5) -> Camera:
    """Table 4 camera: Phantom VEO4K (4096×2304, 6.7 µm) behind a 70/50 relay, hexagonal
    248×151 lenslets of 0.077 mm / 0.308 mm, 60 mm main lens at M = −0.5 or −0.62."""
    lat = Lattice("hexagonal", 248, 151, 0.077)
    return Camera(
        60.0, magnification, lat, 0.308, 0.0067, 4096, 2304, bit_depth=12, relay=70.0 / 50.0
    )


PRESETS = {"imperx_b6620": imperx_b6620, "phantom_veo4k": phantom_veo4k}


def crop_origin(
    camera: Camera, n_s: int, n_t: int, center: tuple[int, int] = (0, 0)
) -> tuple[int, int]:
    """Index (s0, t0) in the full array of the cropped array's lenslet (0, 0)."""
    lat = camera.lattice
    s0 = (lat.n_s - n_s) // 2 + int(center[0])
    t0 = (lat.n_t - n_t) // 2 + int(center[1])
    if lat.kind == "hexagonal":
        t0 -= t0 % 2  # keep the row parity, so the half-pitch row shift is unchanged
    if n_s < 1 or n_t < 1 or s0 < 0 or t0 < 0 or s0 + n_s > lat.n_s or t0 + n_t > lat.n_t:
        raise ValueError(
            f"crop to {n_s}×{n_t} lenslets at {tuple(center)} must lie within the "
            f"{lat.n_s}×{lat.n_t} array"
        )
    return s0, t0


def crop(camera: Camera, n_s: int, n_t: int, center: tuple[int, int] = (0, 0)) -> Camera:
    """The same camera with only a sub-array of ``n_s × n_t`` of its lenslets (the same physical
    lenslets, see ``crop_origin``) and the sensor region under them.

    ``center`` moves the sub-array by whole lenslets (s, t) from the middle of the array.
    Per-lenslet jitter and transmission are cropped with the array; the rest is kept.
    """
    lat = camera.lattice
    s0, t0 = crop_origin(camera, n_s, n_t, center)
    ds = s0 + (n_s - 1) / 2 - (lat.n_s - 1) / 2
    dt = t0 + (n_t - 1) / 2 - (lat.n_t - 1) / 2
    shift = jnp.stack([ds * lat.pitch, dt * lat.row_spacing])
    c, s = jnp.cos(lat.rotation), jnp.sin(lat.rotation)
    shift = jnp.stack([c * shift[0] - s * shift[1], s * shift[0] + c * shift[1]])
    per_lens = {
        name: None if v is None else v[t0 : t0 + n_t, s0 : s0 + n_s]
        for name, v in (("jitter", lat.jitter), ("transmission", lat.transmission))
    }
    new_lat = lat.replace(n_s=n_s, n_t=n_t, offset=lat.offset + shift, **per_lens)
    scale = float(camera.microimage_scale * camera.relay / camera.pixel_pitch)
    extra = 0.5 if lat.kind == "hexagonal" else 0.0
    w = int(math.ceil((n_s + extra) * float(lat.pitch) * scale))
    h = int(math.ceil(n_t * float(lat.row_spacing) * scale))
    sensor_offset = camera.sensor_offset + shift * camera.microimage_scale * camera.relay
    return camera.replace(lattice=new_lat, width_px=w, height_px=h, sensor_offset=sensor_offset)
