"""All perspective views of a frame by the tapered Gaussian kernel, as small matrix products.

The numbers of ``_sample.gaussian(image, centers + uv, sigma, center=centers, radius=radius)``
(the same Gaussian weights and taper, summed in another order: equal within float32 rounding,
≈ 1e-6 relative), arranged so the work vectorises:

- a tap's taper weight ``taper_weight(|p − c|, radius)`` depends on the tap pixel p and the
  lenslet centre c, not on the view, and is 0 beyond ``radius + ½`` px: every view of a lenslet
  reads the same ``M × M`` patch around its centre (M = 2·reach + 1, reach = ⌊radius⌋ + 1 px:
  all the pixels where the taper can be > 0), tapered once;
- the Gaussian is separable and a view's taps are the 7 pixels of each axis nearest its
  position, so the view's sample is ``wyᵀ (taper · patch) wx`` with ``wx``, ``wy`` the (M,)
  Gaussian weights of the patch's columns and rows, zero beyond the 7 taps; for all k views of a
  lenslet that is one (2M × M) @ (M × k) product (the sample and its normalisation);
- the work is cut into blocks of ``rows`` lenslet rows, so a block's patches and weights stay
  in cache.

On the Table-1 frame this replaces 81 · 49 scattered reads and ``hypot`` per lenslet by dense
arithmetic (RESULTS.md, "Issue 15.2"). A non-finite pixel inside a microimage makes all of that
lenslet's samples non-finite (the gather kernel: only those whose taps reach it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike
from lffsi_jax.lightfield._sample import taper_weight

HALF = 3  # taps reach ±3 px around the nearest pixel (``_sample.gaussian``'s default)
_BLOCK_LENSLETS = 1024  # lenslets per block (≈ 10 MB of patches and weights for 81 views)


def patch_reach(centers: np.ndarray) -> int:
    """Static patch half-size (px) for a grid's centres (n_t, n_s ≥ 2, 2): ⌊radius⌋ + 1 for the
    taper radius of ``_decode`` (half the first row's centre spacing − ½ px); the pixels beyond
    lie ≥ reach + ½ > radius + ½ px from the centre, where the taper is 0."""
    c = np.asarray(centers, np.float32)
    radius = np.float32(0.5) * np.linalg.norm(c[0, 1] - c[0, 0]) - np.float32(0.5)
    return int(np.floor(radius)) + 1


def _axis_weights(label, pos, sigma):
    """(L, M, k) Gaussian weights of patch pixels ``label`` (L, M) for positions ``pos`` (L, k),
    px, clipped like ``_sample.gaussian``: zero beyond the 7 taps around the nearest pixel."""
    near = jnp.round(pos)
    d = label[:, :, None] - pos[:, None, :]
    w = jnp.exp(-0.5 * (d / sigma) ** 2)
    return jnp.where(jnp.abs(label[:, :, None] - near[:, None, :]) <= HALF, w, 0.0)


def _block(pad, margin, hw, centers, uv, sigma, radius, reach):
    """(k, rows, n_s) samples of one block of lenslet rows ``centers`` (rows, n_s, 2)."""
    h, w = hw
    m = 2 * reach + 1
    c = centers.reshape(-1, 2)  # (L, 2) (column, row)
    start = jnp.round(c).astype(jnp.int32) - reach
    col = (start[:, 0, None] + jnp.arange(m, dtype=jnp.int32)[None]).astype(jnp.float32)  # (L, M)
    row = (start[:, 1, None] + jnp.arange(m, dtype=jnp.int32)[None]).astype(jnp.float32)
    taper = taper_weight(
        jnp.hypot(col[:, None, :] - c[:, 0, None, None], row[:, :, None] - c[:, 1, None, None]),
        radius,
    )  # (L, M rows, M cols)
    patch = jax.lax.gather(
        pad,
        start[:, ::-1] + margin,
        jax.lax.GatherDimensionNumbers(
            offset_dims=(1, 2), collapsed_slice_dims=(), start_index_map=(0, 1)
        ),
        (m, m),
        mode="clip",
    )
    pos = c[:, None, :] + uv[None]  # (L, k, 2)
    wx = _axis_weights(col, jnp.clip(pos[..., 0], -1.0, w), sigma)  # (L, M, k)
    wy = _axis_weights(row, jnp.clip(pos[..., 1], -1.0, h), sigma)
    both = jnp.concatenate([taper * patch, taper], axis=1)  # (L, 2M, M)
    rows_k = jnp.einsum("lab,lbk->lak", both, wx, precision=jax.lax.Precision.HIGHEST)
    acc = jnp.sum(rows_k[:, :m] * wy, axis=1)
    norm = jnp.sum(rows_k[:, m:] * wy, axis=1)
    return (acc / jnp.maximum(norm, 1e-30)).T.reshape(uv.shape[0], *centers.shape[:2])


def tapered_views(
    image: Float[ArrayLike, "H W"],
    centers: Float[ArrayLike, "n_t n_s 2"],
    uv: Float[ArrayLike, "k 2"],
    sigma: float,
    radius: FloatLike,
    reach: int,
) -> Float[ArrayLike, "k n_t n_s"]:
    """(k, n_t, n_s) Gaussian samples (σ = ``sigma`` px, the taps tapered within ``radius`` px
    of each microimage centre) of ``image`` at ``centers + uv`` (column, row), px.

    ``reach``: static patch half-size, px, from :func:`patch_reach` (it must cover the pixels
    within ``radius + ½`` px of a centre).
    """
    h, w = image.shape
    n_t, n_s = centers.shape[:2]
    rows = max(1, min(n_t, _BLOCK_LENSLETS // n_s))
    n_blocks = -(-n_t // rows)
    # a patch overlapping any tap (x ∈ [−1 − HALF, w + HALF]) lies inside the padded image
    margin = 2 * reach + HALF + 2
    pad = jnp.pad(image, margin)
    c = jnp.concatenate([centers, jnp.broadcast_to(centers[-1:], (n_blocks * rows - n_t, n_s, 2))])
    out = jax.lax.map(
        lambda cb: _block(pad, margin, (h, w), cb, uv, sigma, radius, reach),
        c.reshape(n_blocks, rows, n_s, 2),
    )  # (n_blocks, k, rows, n_s)
    return jnp.moveaxis(out, 1, 0).reshape(uv.shape[0], n_blocks * rows, n_s)[:, :n_t]
