"""All perspective views of a frame by the tapered Gaussian kernel, as block-wise array ops.

The numbers of ``_sample.gaussian(image, centers + uv, sigma, center=centers, radius=radius)``
(the same Gaussian weights and symmetric taper, summed in another order: equal within float32
rounding, ≈ 1e-6 relative, wherever the sample lies within 1 px of the image), arranged so the
work vectorises:

- every view of a lenslet reads the same ``M × M`` patch around its centre (M = 2·reach + 1,
  reach = ⌊radius⌋ + 1 px: all the pixels where the taper can be > 0), gathered once;
- a view at (u, v) taps the 7 pixels of each axis nearest c + (u, v), which lie in the 8 × 8
  block of the patch at ⌊(u, v)⌋ − 3 from ⌊c⌉ in every lenslet (the fractional parts add at
  most one pixel): one static-size slice per view, the same offset for all lenslets of a block;
- there the window ``symmetric_taper`` (the smaller taper of each tap's distance from the centre
  and from the centre's mirror image about the sample) times the separable Gaussian;
- the work is cut into blocks of ``rows`` lenslet rows, so a block's patches stay in cache.

On the Table-1 frame this replaces 81 · 49 scattered reads and ``hypot`` per lenslet by dense
arithmetic (RESULTS.md, "Issue 15.2"); the symmetric window costs the same as the one-sided
taper did (RESULTS.md, "Symmetric view footprints"). A non-finite pixel makes the samples
non-finite of the views whose 8 × 8 block holds it (the gather kernel: those whose 7 × 7 taps
reach it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike
from lffsi_jax.lightfield._sample import symmetric_taper

HALF = 3  # taps reach ±3 px around the nearest pixel (``_sample.gaussian``'s default)
_BLOCK_LENSLETS = 1024  # lenslets per block (≈ 10 MB of patches and weights for 81 views)


def patch_reach(centers: np.ndarray) -> int:
    """Static patch half-size (px) for a grid's centres (n_t, n_s ≥ 2, 2): ⌊radius⌋ + 1 for the
    taper radius of ``_decode`` (half the first row's centre spacing − ½ px); the pixels beyond
    lie ≥ reach + ½ > radius + ½ px from the centre, where the taper is 0."""
    c = np.asarray(centers, np.float32)
    radius = np.float32(0.5) * np.linalg.norm(c[0, 1] - c[0, 0]) - np.float32(0.5)
    return int(np.floor(radius)) + 1


_SPAN = 2 * HALF + 2  # patch pixels a view can tap per axis: round(c + u) − round(c) − ⌊u⌋ ∈ {0, 1}


def _block(pad, margin, hw, centers, uv, sigma, radius, reach):
    """(k, rows, n_s) samples of one block of lenslet rows ``centers`` (rows, n_s, 2)."""
    h, w = hw
    m = 2 * reach + 1
    c = centers.reshape(-1, 2)  # (L, 2) (column, row)
    start = jnp.round(c).astype(jnp.int32) - reach
    patch = jax.lax.gather(
        pad,
        start[:, ::-1] + margin,
        jax.lax.GatherDimensionNumbers(
            offset_dims=(1, 2), collapsed_slice_dims=(), start_index_map=(0, 1)
        ),
        (m, m),
        mode="clip",
    )
    edge = HALF + 1  # zeros around the patch, so every view's taps index inside it
    patch = jnp.pad(patch, ((0, 0), (edge, edge), (edge, edge)))
    grid = jnp.arange(_SPAN, dtype=jnp.float32)

    def one_view(uk):  # (L,) sample and weight of view ``uk`` (2,) in every lenslet
        first = jnp.floor(uk).astype(jnp.int32) - HALF  # first tap − round(c), px (⌊u⌋ − 3)
        taps = jax.lax.dynamic_slice(
            patch, (0, reach + edge + first[1], reach + edge + first[0]), (c.shape[0], _SPAN, _SPAN)
        )
        col = start[:, 0, None] + reach + first[0] + grid[None]  # (L, SPAN) tap columns
        row = start[:, 1, None] + reach + first[1] + grid[None]
        pos = c + uk[None]
        wx = _axis_weights(col, jnp.clip(pos[:, 0], -1.0, w), sigma)  # (L, SPAN)
        wy = _axis_weights(row, jnp.clip(pos[:, 1], -1.0, h), sigma)
        d2 = lambda p: (col - p[:, :1])[:, None] ** 2 + (row - p[:, 1:])[..., None] ** 2  # noqa: E731
        # (L, SPAN rows, SPAN cols) squared distances from the centre and its mirror about pos
        wt = symmetric_taper(d2(c), d2(2.0 * pos - c), radius) * wy[:, :, None] * wx[:, None]
        return jnp.sum(wt * taps, (1, 2)), jnp.sum(wt, (1, 2))

    acc, norm = jax.lax.map(one_view, uv)  # (k, L)
    return (acc / jnp.maximum(norm, 1e-30)).reshape(uv.shape[0], *centers.shape[:2])


def _axis_weights(label, pos, sigma):
    """(L, S) Gaussian weights of tap pixels ``label`` (L, S) for positions ``pos`` (L,), px,
    clipped like ``_sample.gaussian``: zero beyond the 7 taps around the nearest pixel."""
    d = label - pos[:, None]
    w = jnp.exp(-0.5 * (d / sigma) ** 2)
    return jnp.where(jnp.abs(label - jnp.round(pos)[:, None]) <= HALF, w, 0.0)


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
