"""The forward model of the fit: Gaussian particle images in the perspective views at the
projections of 3D points through any ``flow.Projector``, sampled on fixed patches.

A particle of intensity ``I`` and image σ (view px) seen at ``(s, t)`` lights view pixel
``c = (column, row)`` with ``I / (2π σ²) · exp(−|c − (r·s, t)|² / 2σ²)`` (unit volume × I, as
``flow.particle_views``; ``r``: view samples per lenslet along s), or, with ``area``, with
the Gaussian's integral over the pixel ``c ± ½`` (a decoded raw view: each view pixel is the
light one lenslet gathers, so a particle's image is lenslet-quantised, not point-sampled).
A patch is the ``(2R + 1)²`` pixels around the nearest pixel of a projection (static shape)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.special import erf
from jaxtyping import ArrayLike, Float, Int


def project_views(
    projector, uv, xyz: Float[ArrayLike, "3"], resample: int
) -> Float[ArrayLike, "K 2"]:
    """View-pixel ``(column, row)`` of one point ``xyz`` (mm) in every view ``uv (K, 2)``."""
    st = jax.vmap(lambda u: projector(xyz[None, :], u)[0])(uv)
    return st * jnp.asarray([resample, 1.0], jnp.float32)[None, :]


def offsets(radius: int) -> Int[ArrayLike, "W2 2"]:
    """Integer ``(column, row)`` offsets of a patch, ``((2R + 1)², 2)``."""
    o = jnp.arange(-radius, radius + 1)
    return jnp.stack(jnp.meshgrid(o, o, indexing="xy"), -1).reshape(-1, 2)


def patch_pixels(st: Float[ArrayLike, "K 2"], radius: int) -> Int[ArrayLike, "K W2 2"]:
    """Pixels ``(column, row)`` of the patches around the nearest pixels of ``st``."""
    return jnp.round(st).astype(jnp.int32)[:, None, :] + offsets(radius)[None]


def gaussian(pix, st, intensity, sigma, area: bool = False) -> Float[ArrayLike, "..."]:
    """Particle image at integer pixels ``pix (..., 2)`` for a projection ``st (..., 2)``:
    point-sampled, or (``area``) integrated over each pixel."""
    d = pix.astype(jnp.float32) - st
    if area:
        k = 1.0 / (jnp.sqrt(2.0) * jnp.asarray(sigma))
        k = k[..., None] if k.ndim else k
        box = 0.5 * (erf((d + 0.5) * k) - erf((d - 0.5) * k))
        return intensity * jnp.prod(box, axis=-1)
    d2 = jnp.sum(d**2, axis=-1)
    return intensity / (2 * jnp.pi * sigma**2) * jnp.exp(-0.5 * d2 / sigma**2)


def peak(intensity, sigma, area: bool = False):
    """Value of a particle image at a pixel centred on its projection (see :func:`gaussian`)."""
    if area:
        return intensity * erf(0.5 / (jnp.sqrt(2.0) * sigma)) ** 2
    return intensity / (2 * jnp.pi * sigma**2)


def inside(pix, view_shape: tuple[int, int]) -> Float[ArrayLike, "..."]:
    """1 where ``pix (..., 2)`` lies in a view ``(n_t, n_s)``, else 0."""
    ok = (pix[..., 0] >= 0) & (pix[..., 0] < view_shape[1])
    ok = ok & (pix[..., 1] >= 0) & (pix[..., 1] < view_shape[0])
    return ok.astype(jnp.float32)


def sample(
    views: Float[ArrayLike, "K T S"], pix: Int[ArrayLike, "K m 2"]
) -> Float[ArrayLike, "K m"]:
    """Values of ``views`` at pixels ``pix`` (0 outside the views)."""
    k, nt, ns = views.shape
    t = jnp.clip(pix[..., 1], 0, nt - 1)
    s = jnp.clip(pix[..., 0], 0, ns - 1)
    val = views[jnp.arange(k)[:, None], t, s]
    return val * inside(pix, (nt, ns))


def render(st, intensity, sigma, view_shape: tuple[int, int], radius: int, area: bool = False):
    """Views ``(K, n_t, n_s)`` of particles at view pixels ``st (N, K, 2)`` with ``intensity``
    and ``sigma`` ``(N,)``, each drawn on its patch (truncated beyond it; ``area``: see
    :func:`gaussian`)."""
    nt, ns = view_shape
    k = st.shape[1]
    pix = jax.vmap(lambda p: patch_pixels(p, radius))(st)  # (N, K, W2, 2)
    val = gaussian(pix, st[:, :, None, :], intensity[:, None, None], sigma[:, None, None], area)
    ok = inside(pix, view_shape) > 0
    view = jnp.broadcast_to(jnp.arange(k)[None, :, None], pix.shape[:3])
    flat = jnp.where(ok, (view * nt + pix[..., 1]) * ns + pix[..., 0], k * nt * ns)
    out = jnp.zeros(k * nt * ns, jnp.float32).at[flat.ravel()].add(val.ravel(), mode="drop")
    return out.reshape(k, nt, ns)


def scene(q, views, uv, projector, settings, resample: int):
    """View pixels ``st (N, K, 2)`` of the particles ``q (N, 5)`` (x, y, z mm, intensity, σ px)
    and their summed image ``(K, n_t, n_s)`` on the grid of ``views`` (patches of
    ``settings.radius``, ``settings.pixel_area``)."""
    st = jax.vmap(lambda p: project_views(projector, uv, p, resample))(q[:, :3])
    total = render(st, q[:, 3], q[:, 4], views.shape[1:], settings.radius, settings.pixel_area)
    return st, total
