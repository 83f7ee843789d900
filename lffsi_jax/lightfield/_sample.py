"""Image kernels for decoding: bilinear and Gaussian sampling at sub-pixel positions, 3×3 median."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike


def bilinear(
    image: Float[ArrayLike, "H W"], px: Float[ArrayLike, "... 2"]
) -> Float[ArrayLike, "..."]:
    """Bilinear interpolation of ``image`` at pixel coordinates ``px`` (column, row); pixel
    (i, j)'s centre is (j, i). Outside the image the value is 0 (beyond half a pixel past the edge
    pixels)."""
    h, w = image.shape
    pad = jnp.pad(image, 1)  # zero border: positions up to one pixel outside fade to 0
    x = jnp.clip(px[..., 0] + 1.0, 0.0, w + 1.0)
    y = jnp.clip(px[..., 1] + 1.0, 0.0, h + 1.0)
    x0 = jnp.clip(jnp.floor(x), 0, w).astype(jnp.int32)
    y0 = jnp.clip(jnp.floor(y), 0, h).astype(jnp.int32)
    fx, fy = x - x0, y - y0
    flat = pad.reshape(-1)
    stride = w + 2
    i00 = y0 * stride + x0
    v00, v01 = flat[i00], flat[i00 + 1]
    v10, v11 = flat[i00 + stride], flat[i00 + stride + 1]
    top = v00 + fx * (v01 - v00)
    bot = v10 + fx * (v11 - v10)
    return top + fy * (bot - top)


TAPER_PX = 1.5  # width of the tap-weight ramp at the microimage edge, px


def taper_weight(r, radius):
    """Weight of a Gaussian tap whose pixel centre lies ``r`` px from the microimage centre: 1
    up to ``radius`` − 1 px, falling linearly to 0 at ``radius`` + ½ px.

    A hard cut at ``radius`` includes or drops an edge pixel as the fractional part of the
    lenslet centre changes, so the view position of an outer view jittered from lenslet to
    lenslet: on an 11.5 px hexagonal microimage (cut 5.25 px) its light centroid had a std
    over the lenslets of 0.096 px at |uv| = 4.47 px and 0.039 px at 4 px — a fixed-pattern
    disparity noise of up to 0.1 lenslets per view at ±20 mm; with the 1.5 px ramp 0.007 /
    0.008 px (RESULTS.md, "Hexagonal surface noise")."""
    return jnp.clip((radius + 0.5 - r) / TAPER_PX, 0.0, 1.0)


GAUSSIAN_WINDOW = "symmetric"  # the Gaussian's tap window (calibration files: views/window)


def symmetric_taper(d2, m2, radius):
    """Tap weight of a view sample's window: ``taper_weight`` at the tap's distance from the
    microimage centre or at its mirror image's (about the sample position), whichever is
    smaller; ``d2``, ``m2``: those distances squared, px².

    A one-sided taper cut the outer views' footprint on the edge side only. That footprint is
    skewed: its light centroid (``footprint_uv``) lies inside the nominal (u, v), its peak does
    not, and a correlation's peak of a plate far from the focal plane (each footprint pixel a
    different ray, the footprint a blur ∝ depth) moves from one to the other with depth: a
    depth-scale error. Measured on the 96×64 hexagonal Fig. 4 plates: bias −0.12 … +0.23
    microlenses from −20 to +20 mm, +0.10 % scale; with the window symmetric about the sample
    position −0.03 … +0.09, −0.003 % (RESULTS.md, "Symmetric view footprints")."""
    return taper_weight(jnp.sqrt(jnp.maximum(d2, m2)), radius)  # the taper does not increase


def gaussian(
    image: Float[ArrayLike, "H W"],
    px: Float[ArrayLike, "... 2"],
    sigma: FloatLike,
    half: int = 3,
    center: Float[ArrayLike, "... 2"] | None = None,
    radius=None,
) -> Float[ArrayLike, "..."]:
    """Normalised Gaussian-weighted mean (σ = ``sigma`` px) of the ``(2·half + 1)²`` pixels around
    the nearest pixel to each position ``px`` (column, row); out-of-image taps count as 0.

    Unlike bilinear weights, whose spread and skew change with the fractional part of the
    position, the footprint is the same Gaussian (centred on the position) for every sample, up
    to truncation (``half`` = 3, σ ≤ 0.85 px: the nearer tail is cut at ≥ 3σ). With ``center``
    (same shape as ``px``) and ``radius`` (px), a tap at pixel p is weighted by the smaller of
    ``taper_weight(r, radius)`` at its own distance r from ``center`` and at its mirror image's
    (2·px − p): none beyond ``radius`` + ½ px, so a view sample near a microimage's edge takes
    no light from the neighbouring microimage, and the footprint stays symmetric about ``px``
    (:func:`symmetric_taper`)."""
    h, w = image.shape
    pad = jnp.pad(image, half + 1)
    x = jnp.clip(px[..., 0], -1.0, w)
    y = jnp.clip(px[..., 1], -1.0, h)
    x0, y0 = jnp.round(x), jnp.round(y)
    n = 2 * half + 1
    offs = jnp.arange(-half, half + 1, dtype=jnp.float32).reshape((1,) * x.ndim + (n,))
    wx = jnp.exp(-0.5 * ((x0[..., None] + offs - x[..., None]) / sigma) ** 2)  # (..., n)
    wy = jnp.exp(-0.5 * ((y0[..., None] + offs - y[..., None]) / sigma) ** 2)
    stride = w + 2 * (half + 1)
    base = (y0.astype(jnp.int32) + half + 1) * stride + x0.astype(jnp.int32) + half + 1
    flat = pad.reshape(-1)
    acc = jnp.zeros(x.shape, image.dtype)
    if center is None:
        for j in range(n):
            row = sum(wx[..., i] * flat[base + (j - half) * stride + (i - half)] for i in range(n))
            acc = acc + wy[..., j] * row
        return acc / (jnp.sum(wx, -1) * jnp.sum(wy, -1))
    dx = x0[..., None] + offs - center[..., 0, None]  # tap pixel centre − microimage centre
    dy = y0[..., None] + offs - center[..., 1, None]
    mx = x0[..., None] + offs - (2.0 * px[..., 0, None] - center[..., 0, None])  # and from the
    my = y0[..., None] + offs - (2.0 * px[..., 1, None] - center[..., 1, None])  # centre's mirror
    norm = jnp.zeros(x.shape, image.dtype)
    for j in range(n):
        for i in range(n):
            taper = symmetric_taper(
                dx[..., i] ** 2 + dy[..., j] ** 2, mx[..., i] ** 2 + my[..., j] ** 2, radius
            )
            wt = wx[..., i] * wy[..., j] * taper
            acc = acc + wt * flat[base + (j - half) * stride + (i - half)]
            norm = norm + wt
    return acc / jnp.maximum(norm, 1e-30)


def _sort2(a, b):
    return jnp.minimum(a, b), jnp.maximum(a, b)


@jax.jit
def median3x3(image: Float[ArrayLike, "H W"]) -> Float[ArrayLike, "H W"]:
    """3×3 median filter (edge-replicated border), by a 19-exchange median-of-9 network on
    shifted copies so XLA fuses it into one pass (removes hot and dead pixels)."""
    h, w = image.shape
    p = jnp.pad(image, 1, mode="edge")
    v = [p[i : i + h, j : j + w] for i in range(3) for j in range(3)]
    # Paeth's median-of-9 network
    for a, b in ((1, 2), (4, 5), (7, 8), (0, 1), (3, 4), (6, 7), (1, 2), (4, 5), (7, 8)):
        v[a], v[b] = _sort2(v[a], v[b])
    v[3] = jnp.maximum(v[0], v[3])
    v[5] = jnp.minimum(v[5], v[8])
    v[4], v[7] = _sort2(v[4], v[7])
    v[6] = jnp.maximum(v[3], v[6])
    v[4] = jnp.maximum(v[1], v[4])
    v[2] = jnp.minimum(v[2], v[5])
    v[4] = jnp.minimum(v[4], v[7])
    v[4], v[2] = _sort2(v[4], v[2])
    v[4] = jnp.maximum(v[6], v[4])
    return jnp.minimum(v[4], v[2])
