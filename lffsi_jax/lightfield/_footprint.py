"""Where a perspective view looks: the light centroid of its sampling footprint in the microimage.

A view sample at centre + (u, v) is a weighted sum of pixels (``perspective_views``' kernel); each
pixel holds the light of the aperture region it sees. Inside the microimage (the image of the
main-lens aperture, a disk of radius R px) the footprint's light centroid is (u, v), but where the
footprint reaches the disk's edge its outer taps are dark or tapered (``_sample.taper_weight``)
and the centroid moves inwards: for the σ 0.7 px Gaussian on an 11.5 px hexagonal microimage the
views at |uv| = 4.47 px look from 0.937 of their nominal aperture position (the bilinear kernel
0.9995), which shrinks every disparity of the outer views and read as a 1 % depth-scale error
when the DLFC was calibrated with the other kernel. :func:`footprint_uv` gives that centroid;
:func:`aperture_radius` measures R from a white image.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike
from lffsi_jax.lightfield._grid import LensletGrid

_HALF = 4  # px beyond the disk that a local image keeps (the widest kernel reaches 3.5 px)
_MAX_LENSLETS = 64  # fractional centre positions averaged over


def _centroids(uv, fractions, radius, cut, *, size, kernel, supersample):
    """Mean over ``fractions`` of the footprint centroids; eager (a few hundred array ops: a jit
    of the 7 × 7-tap Gaussian would compile for ~20 s)."""
    from lffsi_jax.lightfield._decode import sample

    sub = (jnp.arange(supersample, dtype=jnp.float32) + 0.5) / supersample - 0.5
    pix = jnp.arange(size, dtype=jnp.float32)
    xs = (pix[:, None] + sub[None, :]).reshape(-1)  # sub-pixel positions along an axis

    def one(frac):
        c = size // 2 + frac
        dx, dy = xs - c[0], xs - c[1]
        lit = (dy[:, None] ** 2 + dx[None, :] ** 2 <= radius**2).astype(jnp.float32)
        lit = lit.reshape(size, supersample, size, supersample)
        w = jnp.mean(lit, axis=(1, 3))
        wx = jnp.mean(lit * dx.reshape(1, 1, size, supersample), axis=(1, 3))
        wy = jnp.mean(lit * dy.reshape(size, supersample, 1, 1), axis=(1, 3))
        pts = c[None, :] + uv
        cc = jnp.broadcast_to(c, pts.shape)
        s0, sx, sy = (sample(img, pts, kernel, cc, cut) for img in (w, wx, wy))
        return jnp.stack([sx, sy], -1) / jnp.maximum(s0, 1e-12)[:, None]

    return jnp.mean(jax.vmap(one)(fractions), axis=0)


def footprint_uv(
    uv: Float[ArrayLike, "k 2"], kernel: str, radius_px: FloatLike, grid: LensletGrid | None = None
) -> Float[ArrayLike, "k 2"]:
    """Light centroid (px from the microimage centre) of each view's sampling footprint.

    Args:
        uv: (k, 2) nominal view positions, px. kernel: a ``KERNELS`` name.
        radius_px: radius of the lit microimage disk, px (:func:`aperture_radius`).
        grid: its lenslets' fractional centre positions are averaged over (at most 64 of
            them, evenly spread), and the Gaussian's taps stay within half its pitch of the
            centre, as in ``perspective_views``; None: a uniform 8 × 8 set of fractional
            positions and taps within ``radius_px``.

    Returns:
        (k, 2) centroids; (u, v) where the footprint lies inside the disk, less near its edge.
    """
    from lffsi_jax.lightfield._decode import KERNELS

    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {tuple(KERNELS)}, got {kernel!r}")
    if not float(radius_px) > 0:
        raise ValueError(f"radius_px must be > 0, got {radius_px}")
    if grid is None:
        g = (np.arange(8) + 0.5) / 8
        frac = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    else:
        c = np.asarray(grid.centers)[np.asarray(grid.valid)].reshape(-1, 2)
        if c.shape[0] == 0:
            raise ValueError("the lenslet grid has no valid lenslets")
        frac = (c - np.round(c))[:: max(1, c.shape[0] // _MAX_LENSLETS)]
    uv = jnp.asarray(uv, jnp.float32)
    size = (
        2 * int(np.ceil(float(radius_px) + float(jnp.max(jnp.abs(uv)) if uv.size else 0.0)))
        + 2 * _HALF
        + 1
    )
    size = max(size, 2 * int(np.ceil(float(radius_px))) + 2 * _HALF + 1)
    cut = float(radius_px) - 0.5 if grid is None else 0.5 * float(grid.pitch_px) - 0.5
    return _centroids(
        uv,
        jnp.asarray(frac, jnp.float32),
        jnp.asarray(radius_px, jnp.float32),
        cut,
        size=size,
        kernel=kernel,
        supersample=6,
    )


def aperture_radius(white: Float[ArrayLike, "H W"], grid: LensletGrid) -> float:
    """Radius (px) of the lit microimage disk: √(A/π), A the median over the valid lenslets of a
    microimage's light divided by its centre value (dark-subtracted ``white``)."""
    w = np.asarray(white, np.float32)
    if w.shape != tuple(grid.image_shape):
        raise ValueError(
            f"white image shape {w.shape} differs from the grid's image shape {grid.image_shape}"
        )
    rows, cols = np.indices(w.shape)
    px = jnp.asarray(np.stack([cols, rows], -1).reshape(-1, 2), jnp.float32)
    st, inside = (np.asarray(a) for a in grid.nearest_lenslet(px))
    idx = np.where(inside, st[:, 1] * grid.n_s + st[:, 0], grid.n_s * grid.n_t)
    light = np.bincount(idx, w.reshape(-1), grid.n_s * grid.n_t + 1)[:-1]
    from lffsi_jax.lightfield._sample import bilinear

    peak = np.asarray(bilinear(jnp.asarray(w), grid.centers)).reshape(-1)
    ok = (
        np.asarray(grid.valid).reshape(-1) & (peak > 0.5 * np.median(peak[peak > 0]))
        if np.any(peak > 0)
        else None
    )
    if ok is None or not ok.any():
        raise ValueError(
            "white image: no lit microimage centres; check the white image and the lenslet grid"
        )
    return float(np.sqrt(np.median(light[ok] / peak[ok]) / np.pi))
