"""Differentiable forward rendering of plenoptic raw images.

Point sources (tracer particles) are traced forwards over the main-lens aperture and
splatted on the sensor; textured surfaces are rendered by tracing pixel rays backwards
onto the surface. Both stream over chunks (`lax.scan`) so memory is bounded by a chunk.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float, PRNGKeyArray

from lffsi_jax._types import FloatLike
from lffsi_jax.optics._camera import Camera
from lffsi_jax.optics._sampling import _GOLDEN_ANGLE, hash_uniform, quasi_random
from lffsi_jax.optics._trace import (
    lenslet_candidates_xy,
    pixel_ray_weighted_xy,
    ray_through_xy,
    trace_weighted_xy,
)

SURFACE_SAMPLINGS = ("quasi", "random", "grid")
_OFF_IMAGE = -4.0  # column of blocked rays: every bilinear/3×3 tap falls outside


def _splat_xy(
    image: Float[ArrayLike, "H W"], col, row, value, kind: str, sigma: FloatLike
) -> Float[ArrayLike, "H W"]:
    """Deposit ``value`` at fractional pixel positions (col, row), all of shape (n,)."""
    h, w = image.shape
    if kind == "bilinear":
        c0, r0 = jnp.floor(col), jnp.floor(row)
        fc, fr = col - c0, row - r0
        offs = ((0, 0), (1, 0), (0, 1), (1, 1))
        wts = ((1 - fc) * (1 - fr), fc * (1 - fr), (1 - fc) * fr, fc * fr)
    elif kind == "gaussian":
        c0, r0 = jnp.round(col), jnp.round(row)
        offs = tuple((dc, dr) for dr in (-1, 0, 1) for dc in (-1, 0, 1))
        raw = [
            jnp.exp(-0.5 * ((c0 + dc - col) ** 2 + (r0 + dr - row) ** 2) / sigma**2)
            for dc, dr in offs
        ]
        norm = sum(raw)
        wts = tuple(r / norm for r in raw)
    else:
        raise ValueError(f"splat must be 'bilinear' or 'gaussian', got {kind!r}")
    ci = c0.astype(jnp.int32)
    ri = r0.astype(jnp.int32)
    idx, vals = [], []
    for (dc, dr), wt in zip(offs, wts, strict=True):
        cc, rr = ci + dc, ri + dr
        inside = (cc >= 0) & (cc < w) & (rr >= 0) & (rr < h)
        idx.append(jnp.where(inside, rr * w + cc, h * w))
        vals.append(wt * value)
    flat = image.reshape(-1).at[jnp.concatenate(idx)].add(jnp.concatenate(vals), mode="drop")
    return flat.reshape(h, w)


@functools.partial(jax.jit, static_argnames=("kind",))
def splat(
    image: Float[ArrayLike, "H W"],
    px: Float[ArrayLike, "n 2"],
    value: Float[ArrayLike, "n"],
    kind: str = "bilinear",
    sigma: FloatLike = 0.6,
) -> Float[ArrayLike, "H W"]:
    """Deposit ``value`` at fractional pixel positions ``px`` (column, row); energy-conserving
    inside the image, deposits that fall outside are dropped."""
    return _splat_xy(image, px[:, 0], px[:, 1], value, kind, sigma)


@eqx.filter_jit
def render_particles(
    camera: Camera,
    positions: Float[ArrayLike, "n 3"],
    intensities: Float[ArrayLike, "n"],
    key: PRNGKeyArray,
    *,
    rays_per_particle: int = 64,
    chunk: int = 512,
    kernel: str = "bilinear",
    kernel_sigma_px: FloatLike = 0.6,
    sampling: str = "stratified",
    diameter_mm: FloatLike = 0.0,
) -> Float[ArrayLike, "H W"]:
    """Raw image of point-like particles.

    Args:
        positions: particle centres (x, y, z), mm.
        intensities: total light of each particle reaching the full aperture (image units).
        key: PRNG key seeding the aperture samples (hashed per particle and ray).
        rays_per_particle: rays over the main-lens aperture per particle.
        chunk: at most this many particles traced per scan step (bounds memory; n ≥ 3 particles
            are split into ≥ 3 steps, whose sums differ from one step's only by float rounding).
        kernel: sensor deposit, ``"bilinear"`` or ``"gaussian"`` (3×3, σ = ``kernel_sigma_px``).
        sampling: aperture pattern, ``"stratified"`` or ``"random"``.
        diameter_mm: Gaussian particle extent (4σ) in object space; 0 = point.

    Returns:
        float image (height_px, width_px); energy per particle = intensity × (fraction of rays
        that reach the sensor) × their mean weight (``optics.ray_weight_xy``: cos⁴ vignetting and
        lenslet transmission, when the camera has them).
    """
    n = positions.shape[0]
    # ≥ 3 chunks (when n ≥ 3): the pipelined scan below needs ≥ 2 steps, or XLA inlines it
    chunk = max(1, min(chunk, -(-n // 3)))
    n_chunks = max(1, -(-n // chunk))
    pad = n_chunks * chunk - n
    pos = jnp.pad(positions, ((0, pad), (0, 0))).reshape(n_chunks, chunk, 3)
    val = jnp.pad(intensities, (0, pad)).reshape(n_chunks, chunk)
    index = jnp.arange(n_chunks * chunk).reshape(n_chunks, chunk)
    seed = jax.random.bits(key, (), jnp.uint32)
    ray_index = jnp.arange(rays_per_particle)
    radius = 0.5 * camera.aperture

    def aperture_samples(i):
        """Per-particle aperture points from hashed uniforms (cheap, reproducible from ``key``)."""
        h = lambda salt: hash_uniform(i, ray_index, seed, salt).astype(positions.dtype)  # noqa: E731
        if sampling == "stratified":  # sunflower pattern, random rotation and radial jitter
            r = radius * jnp.sqrt((ray_index + h(0)) / rays_per_particle)
            phi = ray_index * _GOLDEN_ANGLE + 2 * jnp.pi * hash_uniform(i, 0, seed, 1).astype(
                positions.dtype
            )
        elif sampling == "random":
            r, phi = radius * jnp.sqrt(h(0)), 2 * jnp.pi * h(1)
        else:
            raise ValueError(f"sampling must be 'stratified' or 'random', got {sampling!r}")
        return r * jnp.cos(phi), r * jnp.sin(phi), h

    def one_particle(p, i):
        ax, ay, h = aperture_samples(i)
        if (
            diameter_mm > 0
        ):  # static: a point source needs no jitter; Gaussian offsets by Box–Muller
            rad = jnp.sqrt(-2 * jnp.log(jnp.maximum(h(2), 1e-7))) * (diameter_mm / 4.0)
            ox, oy = (
                p[0] + rad * jnp.cos(2 * jnp.pi * h(3)),
                p[1] + rad * jnp.sin(2 * jnp.pi * h(3)),
            )
            oz = p[2] + (diameter_mm / 4.0) * jnp.sqrt(
                -2 * jnp.log(jnp.maximum(h(4), 1e-7))
            ) * jnp.cos(2 * jnp.pi * h(5))
            ray = jax.vmap(ray_through_xy, (None, 0, 0, 0, 0, 0))(camera, ox, oy, oz, ax, ay)
        else:
            ray = ray_through_xy(camera, p[0], p[1], p[2], ax, ay)
        col, row, ok, weight = trace_weighted_xy(camera, *ray)
        # one complex output: XLA:CPU then evaluates the trace once per ray into one buffer;
        # separate outputs are separate fusions, each re-tracing the ray (and, fused into the
        # scatter's indices and updates, once per deposit). Blocked rays go off the image.
        hit = jax.lax.complex(jnp.where(ok, col, _OFF_IMAGE), row)
        return hit, weight

    def trace_chunk(xs):
        """Sensor hits (complex col + i·row, shape (chunk·rays,)) and deposits of one chunk."""
        p, v, i = xs
        hit, weight = jax.vmap(one_particle)(p, i)
        w = jnp.broadcast_to((v / rays_per_particle)[:, None], hit.shape)
        if weight is not None:  # cos⁴ vignetting, lenslet transmission
            w = w * weight
        return hit.reshape(-1), w.reshape(-1)

    def deposit(img, traced):
        hit, w = traced
        return _splat_xy(img, jnp.real(hit), jnp.imag(hit), w, kernel, kernel_sigma_px)

    def step(carry, xs):  # pipelined: splat chunk k - 1 (a loop carry), trace chunk k
        img, traced = carry
        return (deposit(img, traced), trace_chunk(xs)), None

    img0 = jnp.zeros((camera.height_px, camera.width_px), dtype=positions.dtype)
    first = trace_chunk((pos[0], val[0], index[0]))
    (img, last), _ = jax.lax.scan(step, (img0, first), (pos[1:], val[1:], index[1:]))
    return deposit(img, last)


@eqx.filter_jit
def render_surface(
    camera: Camera,
    surface,
    key: PRNGKeyArray,
    *,
    samples_per_pixel: int = 16,
    rows_per_chunk: int = 16,
    jitter: bool = True,
    sampling: str = "quasi",
) -> Float[ArrayLike, "H W"]:
    """Raw image of a textured surface (any object with elementwise ``intersect_xy(x0, y0, tx, ty)
    -> (z, hit)`` and ``radiance_xy(x, y)``, e.g. ``synth.Plate``), by tracing pixel rays backwards.

    Each pixel averages ``samples_per_pixel`` rays over the pixel area × its lenslet's cell
    (5 variates: pixel x, y; cell x, y; hexagon rhombus), drawn by ``sampling``:

    - ``"quasi"``: jointly quasi-random (R_5 sequence);
    - ``"grid"``: a regular g × g grid of stratum centres over the pixel, paired with the
      transposed g × g grid over the cell (``samples_per_pixel`` = g² must be a square);
    - ``"random"``: independent uniform variates per pixel and sample (``jitter`` is ignored).

    With ``jitter`` each pixel gets its own random shift of the quasi/grid pattern
    (Cranley–Patterson rotation, hashed from the pixel index and ``key``; unbiased), else every
    pixel uses the same pattern. Rays blocked by the aperture contribute zero, so vignetting is
    rendered; each ray is weighted by ``optics.ray_weight_xy`` (cos⁴, lenslet transmission).

    Returns:
        float image (height_px, width_px) in the surface's radiance units.
    """
    h, w = camera.height_px, camera.width_px
    n_chunks = -(-h // rows_per_chunk)
    base = _surface_pattern(sampling, samples_per_pixel).astype(camera.pixel_pitch.dtype)
    seed = jax.random.bits(key, (), jnp.uint32)

    def chunk_rows(i):
        rows = i * rows_per_chunk + jnp.arange(rows_per_chunk)
        rr, cc = jnp.meshgrid(rows, jnp.arange(w), indexing="ij")
        rr, cc = rr[..., None], cc[..., None]  # (rows, w, 1) against samples (1, 1, s)
        u = [base[None, None, :, k] for k in range(5)]
        if sampling == "random":
            pix, j = cc + w * rr, jnp.arange(samples_per_pixel)[None, None, :]
            u = [hash_uniform(pix, j, seed, k).astype(base.dtype) for k in range(5)]
        elif jitter:
            u = [
                jnp.mod(u[k] + hash_uniform(cc, rr, seed, k).astype(base.dtype), 1.0)
                for k in range(5)
            ]
        cands = None  # jittered array: the candidate lenslets once per pixel, not per ray
        if camera.lattice.jitter is not None:
            cands = lenslet_candidates_xy(camera, cc, rr, margin_px=0.71)
        x0, y0, tx, ty, ok, weight = pixel_ray_weighted_xy(
            camera, cc + u[0] - 0.5, rr + u[1] - 0.5, u[2], u[3], u[4], candidates=cands
        )
        z, hit = surface.intersect_xy(x0, y0, tx, ty)
        value = jnp.where(ok & hit, surface.radiance_xy(x0 + tx * z, y0 + ty * z), 0.0)
        if weight is not None:
            value = value * weight
        return jnp.mean(value, axis=-1)

    img = jax.lax.map(chunk_rows, jnp.arange(n_chunks))
    return img.reshape(n_chunks * rows_per_chunk, w)[:h]


def _surface_pattern(sampling: str, n: int) -> Float[ArrayLike, "n 5"]:
    """The per-pixel base pattern of ``render_surface`` (see its ``sampling``)."""
    if sampling not in SURFACE_SAMPLINGS:
        raise ValueError(
            f"render_surface: sampling must be one of {SURFACE_SAMPLINGS}, got {sampling!r}"
        )
    if sampling != "grid":
        return quasi_random(n, 5)  # "random" replaces it per pixel
    g = int(round(n**0.5))
    if g * g != n:
        raise ValueError(
            f"render_surface: sampling='grid' needs a square samples_per_pixel "
            f"(1, 4, 9, 16, 25, …), got {n}; pick another or use sampling='quasi'"
        )
    a, b = (jnp.arange(n) // g + 0.5) / g, (jnp.arange(n) % g + 0.5) / g
    return jnp.stack([a, b, b, a, (jnp.arange(n) + 0.5) / n], axis=-1)
