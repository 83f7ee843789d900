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


_TRACE_RAYS = 1 << 20  # rays traced per group of chunks (12 MB of hits and weights)
_PAD = 3  # image border of the splat's canvas: a 2×2 or 3×3 window at a valid start stays in it


def _splat_xy(
    image: Float[ArrayLike, "H W"], col, row, value, kind: str, sigma: FloatLike
) -> Float[ArrayLike, "H W"]:
    """Deposit ``value`` at fractional pixel positions (col, row), all of shape (n,)."""
    h, w = image.shape
    canvas = _splat_padded(jnp.pad(image, _PAD), col, row, value, kind, sigma)
    return canvas[_PAD : _PAD + h, _PAD : _PAD + w]


def _splat_padded(
    canvas: Float[ArrayLike, "Hp Wp"], col, row, value, kind: str, sigma: FloatLike
) -> Float[ArrayLike, "Hp Wp"]:
    """``_splat_xy`` on the image padded by ``_PAD`` pixels (the canvas).

    One window scatter (a 2×2 or 3×3 window of weights per deposit): one index pair per
    deposit instead of one per tap, and no bounds checks (``promise_in_bounds``): a window that
    misses the image, or a NaN position, goes to the corner of the padding; cropping the
    padding drops the taps off the image.
    """
    h, w = canvas.shape[0] - 2 * _PAD, canvas.shape[1] - 2 * _PAD
    if kind == "bilinear":
        c0, r0 = jnp.floor(col), jnp.floor(row)
        fc, fr = col - c0, row - r0
        wc, wr = (1 - fc, fc), (1 - fr, fr)
    elif kind == "gaussian":
        c0, r0 = jnp.round(col), jnp.round(row)
        wc = [jnp.exp(-0.5 * (c0 + d - col) ** 2 / sigma**2) for d in (-1, 0, 1)]
        wr = [jnp.exp(-0.5 * (r0 + d - row) ** 2 / sigma**2) for d in (-1, 0, 1)]
        norm = sum(wc) * sum(wr)  # the 3×3 Gaussian is separable: weights wr ⊗ wc / Σ
        wc = [c / norm for c in wc]
        c0, r0 = c0 - 1, r0 - 1
    else:
        raise ValueError(f"splat must be 'bilinear' or 'gaussian', got {kind!r}")
    k = len(wc)
    # window start in the padded canvas; float tests, so NaN and huge positions go to (0, 0)
    ok = (c0 > -k) & (c0 < w) & (r0 > -k) & (r0 < h)
    start = jnp.stack(
        [
            jnp.where(ok, r0 + _PAD, 0.0).astype(jnp.int32),
            jnp.where(ok, c0 + _PAD, 0.0).astype(jnp.int32),
        ],
        axis=-1,
    )
    wc = jnp.stack(wc, axis=-1) * value[:, None]
    win = jnp.stack(wr, axis=-1)[:, :, None] * wc[:, None, :]  # (n, k rows, k cols)
    dims = jax.lax.ScatterDimensionNumbers(
        update_window_dims=(1, 2), inserted_window_dims=(), scatter_dims_to_operand_dims=(0, 1)
    )
    return jax.lax.scatter_add(canvas, start, win, dims, mode="promise_in_bounds")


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
    diameter_mm: float = 0.0,
) -> Float[ArrayLike, "H W"]:
    """Raw image of point-like particles.

    Args:
        positions: particle centres (x, y, z), mm.
        intensities: total light of each particle reaching the full aperture (image units).
        key: PRNG key seeding the aperture samples (hashed per particle and ray).
        rays_per_particle: rays over the main-lens aperture per particle.
        chunk: particles splatted per scan step; the trace runs on groups of chunks of
            ≤ 2²⁰ rays (memory ≈ 12 B per ray of a group). Sums over other chunkings differ
            only by float rounding.
        kernel: sensor deposit, ``"bilinear"`` or ``"gaussian"`` (3×3, σ = ``kernel_sigma_px``).
        sampling: aperture pattern, ``"stratified"`` or ``"random"``.
        diameter_mm: Gaussian particle extent (4σ) in object space; 0 = point (a Python
            float: it selects the point-source program).

    Returns:
        float image (height_px, width_px); energy per particle = intensity × (fraction of rays
        that reach the sensor) × their mean weight (``optics.ray_weight_xy``: cos⁴ vignetting and
        lenslet transmission, when the camera has them).
    """
    n = positions.shape[0]
    # chunks of `chunk` particles, traced `group` chunks at a time (one vmapped fusion whose
    # output is materialised before the splat, so each ray is traced once) and splatted one
    # chunk per step of an inner scan
    chunk = max(1, min(chunk, n))
    group = max(1, min(-(-n // chunk), _TRACE_RAYS // (chunk * rays_per_particle)))
    n_groups = max(1, -(-n // (chunk * group)))
    pad = n_groups * group * chunk - n
    # particles in raster order of their position (bands of 8 lenslets): each splat step then
    # deposits into a few rows of the image (cache); the hashed rays follow the particle's
    # index, so only the order of the sums changes
    band = jnp.floor(positions[:, 1] / (8.0 * camera.object_pitch))
    order = jnp.lexsort((positions[:, 0], band))
    shape = (n_groups, group, chunk)
    pos = jnp.pad(positions[order], ((0, pad), (0, 0))).reshape(*shape, 3)
    val = jnp.pad(intensities[order], (0, pad)).reshape(shape)
    index = jnp.pad(order, (0, pad)).reshape(shape)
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
        """Sensor hits (complex col + i·row) and deposits of one chunk, both (chunk, rays)."""
        p, v, i = xs
        hit, weight = jax.vmap(one_particle)(p, i)
        w = jnp.broadcast_to((v / rays_per_particle)[:, None], hit.shape)
        if weight is not None:  # cos⁴ vignetting, lenslet transmission
            w = w * weight
        return hit, w  # (chunk, rays): flattened by the splat (a flat output here is 3× slower)

    def deposit(canvas, traced):
        hit, w = traced[0].reshape(-1), traced[1].reshape(-1)
        return _splat_padded(canvas, jnp.real(hit), jnp.imag(hit), w, kernel, kernel_sigma_px)

    def group_step(canvas, xs):
        traced = jax.vmap(trace_chunk)(xs)  # (group, chunk · rays): materialised, then splatted
        return jax.lax.scan(lambda c, t: (deposit(c, t), None), canvas, traced)[0], None

    h, w = camera.height_px, camera.width_px
    canvas = jnp.zeros((h + 2 * _PAD, w + 2 * _PAD), dtype=positions.dtype)
    canvas, _ = jax.lax.scan(group_step, canvas, (pos, val, index))
    return canvas[_PAD : _PAD + h, _PAD : _PAD + w]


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
