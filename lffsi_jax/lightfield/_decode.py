"""Decoding: raw image + lenslet grid → light field and perspective views.

The sample of perspective (u, v) at lenslet (s, t) is the raw image interpolated bilinearly at
``centers[t, s] + (u, v)`` (px), i.e. the ray through that lenslet's centre and the main-lens
aperture point ``camera.baseline(uv)``. ``perspective_views(kernel="gaussian")`` takes a
normalised Gaussian of σ 0.7 px there instead: the microimage pitch is not a whole number of
pixels (Table 1: 14.03 px), so the fractional part of the centres drifts across the array and
bilinear weights give every lenslet a slightly different angular footprint (width and skew);
each view is then the scene under a lenslet-dependent blur, not a shifted copy of the centre
view, which left a per-window disparity scale error of ≈ 0.5 % at ±20 mm (Fig. 4; see
``benchmarks/RESULTS.md``). Everything for all views and lenslets is one gather in
one jitted call, chunked over views with ``lax.map`` to bound memory.
"""

from __future__ import annotations

from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float, Real

from lffsi_jax._types import FloatLike, NumArray
from lffsi_jax.lightfield._fill import fill_lenslets
from lffsi_jax.lightfield._flat import flat_field
from lffsi_jax.lightfield._grid import STATUS, LensletGrid, row_shift
from lffsi_jax.lightfield._sample import bilinear, gaussian
from lffsi_jax.lightfield._tapered import patch_reach, tapered_views

_WHITE_FLOOR = 0.05  # devignetting: samples with less of their footprint lit and good → 0


class LightField(eqx.Module):
    """A decoded 4D light field L[s, t, u, v].

    Axis order: ``data[iv, iu, t, s] = L[s, t, u[iu], v[iv]]``, so ``data[iv, iu]`` is the
    perspective view P_{u,v}[t, s] and ``views()`` is a (k, n_t, n_s) view stack. Native lattice:
    for a hexagonal grid lenslet (s, t) sits at continuous coordinates ``st[t, s]``;
    ``perspective_views`` resamples onto a rectangular grid.

    Attributes:
        data: (n_v, n_u, n_t, n_s) samples (raw units, or devignetted).
        u, v: angular coordinates, px from the microimage centre, shapes (n_u,), (n_v,).
        st: continuous lenslet coordinates (s_c, t_c) of every lenslet, (n_t, n_s, 2).
        valid: lenslets of the grid that are valid, (n_t, n_s).
        kind: lattice kind (static).
    """

    data: Float[ArrayLike, "n_v n_u n_t n_s"]
    u: Float[ArrayLike, " n_u"]
    v: Float[ArrayLike, " n_v"]
    st: Float[ArrayLike, "n_t n_s 2"]
    valid: Bool[ArrayLike, "n_t n_s"]
    kind: str = eqx.field(static=True)

    @property
    def uv(self) -> Float[ArrayLike, "k 2"]:
        """(u, v) of each view of ``views()``, v-major (u varies fastest), px."""
        vv, uu = jnp.meshgrid(self.v, self.u, indexing="ij")
        return jnp.stack([uu.reshape(-1), vv.reshape(-1)], axis=-1)

    def views(self) -> Float[ArrayLike, "k n_t n_s"]:
        """All perspective views as one stack, in the order of ``uv``."""
        return self.data.reshape(-1, *self.data.shape[2:])

    def view(self, iu: int, iv: int) -> Float[ArrayLike, "n_t n_s"]:
        """Perspective view P_{u[iu], v[iv]}[t, s]."""
        return self.data[iv, iu]


def sample(
    image: Float[ArrayLike, "H W"],
    px: Float[ArrayLike, "... 2"],
    kernel: str,
    center=None,
    radius=None,
) -> Float[ArrayLike, "..."]:
    """``image`` sampled at pixel positions ``px`` (column, row) with a ``KERNELS`` kernel; the
    Gaussian's taps stay within ``radius`` px of the microimage ``center`` (``gaussian``)."""
    sigma = KERNELS[kernel]
    return (
        gaussian(image, px, sigma, center=center, radius=radius)
        if sigma > 0
        else bilinear(image, px)
    )


def _sample_views(raw, centers, uv, chunk, kernel="bilinear", reach=None):
    """(k, n_t, n_s) samples of ``raw`` at centers + uv by ``kernel``, ``chunk`` views at a time;
    the Gaussian with a static patch ``reach`` (``_tapered.patch_reach``) as matrix products."""
    k = uv.shape[0]
    radius = (
        0.5 * jnp.linalg.norm(centers[0, 1] - centers[0, 0]) - 0.5 if centers.shape[1] > 1 else None
    )
    if KERNELS[kernel] > 0 and radius is not None and reach is not None:
        return tapered_views(raw, centers, uv, KERNELS[kernel], radius, reach)
    n_chunks = -(-k // chunk)
    pad = jnp.concatenate([uv, jnp.zeros((n_chunks * chunk - k, 2), uv.dtype)]).reshape(
        n_chunks, chunk, 2
    )
    c = jnp.broadcast_to(centers[None], (chunk, *centers.shape))

    def one_chunk(uvc):
        return sample(
            raw,
            centers[None] + uvc[:, None, None, :],
            kernel,
            None if radius is None else c,
            radius,
        )

    out = jax.lax.map(one_chunk, pad)
    return out.reshape(n_chunks * chunk, *centers.shape[:2])[:k]


def _reach(grid: LensletGrid, kernel: str) -> int | None:
    """The Gaussian's static patch half-size for ``grid`` (``_tapered.patch_reach``); None for
    the bilinear kernel, a single-column grid, or centres that are traced (the gather path)."""
    if KERNELS[kernel] == 0 or grid.n_s < 2 or isinstance(grid.centers, jax.core.Tracer):
        return None
    return patch_reach(np.asarray(grid.centers[:1, :2]))


@partial(jax.jit, static_argnames=("chunk", "kernel", "reach"))
def _decode_kernel(
    raw, dark, white, centers, uv, chunk, kernel="bilinear", status=None, reach=None
):
    """(k, n_t, n_s) samples; with ``white``: flat-fielded per pixel, devignetted, and the
    samples of unlit lenslets (< 5 % of the footprint lit and good, or ``status`` ``missing``;
    not ``edge``) filled from their neighbours (``_fill``)."""
    img = raw.astype(jnp.float32) - dark
    if white is None:
        return _sample_views(img, centers, uv, chunk, kernel, reach)
    correction, weight = flat_field(white)  # per-pixel gain and bad pixels (``_flat``)
    vals = _sample_views(img * correction, centers, uv, chunk, kernel, reach)
    wv = _sample_views(weight, centers, uv, chunk, kernel, reach)  # footprint's good fraction
    lit = wv > _WHITE_FLOOR
    vals = jnp.where(lit, vals / jnp.maximum(wv, 1e-12), 0.0)
    if status is None:
        return vals
    bad = (~lit | (status == STATUS.index("missing"))[None]) & (status != STATUS.index("edge"))[
        None
    ]
    return fill_lenslets(vals, bad)


def _prepare(raw, grid: LensletGrid, dark, white):
    raw = jnp.asarray(raw)
    if raw.shape != grid.image_shape:
        raise ValueError(
            f"raw image shape {raw.shape} differs from the grid's image shape {grid.image_shape}"
        )
    d = jnp.zeros((), jnp.float32) if dark is None else jnp.asarray(dark, jnp.float32)
    if d.ndim and d.shape != raw.shape:
        raise ValueError(f"dark image shape {d.shape} differs from the raw image's {raw.shape}")
    w = None
    if white is not None:
        w = jnp.asarray(white, jnp.float32)
        if w.shape != raw.shape:
            raise ValueError(
                f"white image shape {w.shape} differs from the raw image's {raw.shape}"
            )
        w = jnp.maximum(w - d, 0.0)
    return raw, d, w


KERNELS = {"bilinear": 0.0, "gaussian": 0.7}  # view-sampling kernels and their σ, px


def _chunk_for(grid, k):
    """Views per chunk: bounded to ~4 M samples per step."""
    return int(max(1, min(k, (4 << 20) // max(1, grid.n_s * grid.n_t))))


def decode(
    raw: Real[ArrayLike, "H W"],
    grid: LensletGrid,
    *,
    n_uv: int = 9,
    uv_step: FloatLike = 1.0,
    dark: Float[ArrayLike, "H W"] | None = None,
    devignette_white: Float[ArrayLike, "H W"] | None = None,
) -> LightField:
    """Decode a raw image into the light field on an ``n_uv × n_uv`` angular grid.

    Args:
        raw: raw plenoptic image (any numeric dtype), shape ``grid.image_shape``.
        grid: the lenslet grid (``fit_grid``).
        n_uv: views per angular axis (odd: the centre view u = v = 0 is included).
        uv_step: angular step between views, px (1 = one sensor pixel; any float).
        dark: dark image subtracted from ``raw`` (and from the white).
        devignette_white: white image; the frame is divided by it pixel by pixel (``_flat``:
            in units of its mean lit level; bad and unlit pixels left out), samples with under
            5 % of their footprint lit are 0, and those of unlit lenslets are filled (``_fill``).

    Returns:
        :class:`LightField` with u = v = (i − n_uv//2)·uv_step, i = 0 … n_uv−1.
    """
    n_uv = int(n_uv)
    if n_uv < 1 or n_uv % 2 == 0:
        raise ValueError(f"n_uv must be a positive odd number of views per axis, got {n_uv}")
    raw, d, w = _prepare(raw, grid, dark, devignette_white)
    ax = (jnp.arange(n_uv, dtype=jnp.float32) - n_uv // 2) * jnp.float32(uv_step)
    vv, uu = jnp.meshgrid(ax, ax, indexing="ij")
    uv = jnp.stack([uu.reshape(-1), vv.reshape(-1)], axis=-1)
    vals = _decode_kernel(
        raw, d, w, grid.centers, uv, _chunk_for(grid, n_uv * n_uv), status=grid.status
    )
    return LightField(
        vals.reshape(n_uv, n_uv, grid.n_t, grid.n_s),
        ax,
        ax,
        grid.st_coords(),
        grid.valid,
        grid.kind,
    )


def resample_rows(views: Float[ArrayLike, "k n_t n_s"], kind: str, resample: int):
    """Resample native-lattice views onto the rectangular grid s_c = j/resample, t_c = i.

    Linear interpolation along each row between its lenslets (which sit at s + shift(t)), edge
    values held beyond a row's ends. Returns (views (k, n_t, resample·n_s), st (n_t, S, 2)).
    """
    k, n_t, n_s = views.shape
    n_out = resample * n_s
    sc = jnp.arange(n_out, dtype=jnp.float32) / resample
    t = jnp.arange(n_t, dtype=jnp.float32)
    q = sc[None, :] - row_shift(kind, t)[:, None]  # fractional lenslet index in each row
    q = jnp.clip(q, 0.0, n_s - 1.0)
    q0 = jnp.clip(jnp.floor(q), 0, max(n_s - 2, 0)).astype(jnp.int32)
    f = q - q0
    q1 = jnp.minimum(q0 + 1, n_s - 1)
    a = jnp.take_along_axis(views, jnp.broadcast_to(q0[None], (k, n_t, n_out)), axis=2)
    b = jnp.take_along_axis(views, jnp.broadcast_to(q1[None], (k, n_t, n_out)), axis=2)
    out = a + f[None] * (b - a)
    tt, ss = jnp.meshgrid(t, sc, indexing="ij")
    return out, jnp.stack([ss, tt], axis=-1)


@partial(jax.jit, static_argnames=("kind", "resample", "chunk", "kernel", "reach"))
def _views_kernel(
    raw,
    dark,
    white,
    centers,
    uv,
    *,
    kind,
    resample,
    chunk,
    kernel="bilinear",
    status=None,
    reach=None,
):
    vals = _decode_kernel(raw, dark, white, centers, uv, chunk, kernel, status, reach)
    if kind == "rectangular" and resample == 1:
        t, s = jnp.meshgrid(
            jnp.arange(centers.shape[0], dtype=jnp.float32),
            jnp.arange(centers.shape[1], dtype=jnp.float32),
            indexing="ij",
        )
        return vals, jnp.stack([s, t], axis=-1)
    return resample_rows(vals, kind, resample)


def perspective_views(
    raw: Real[ArrayLike, "H W"],
    grid: LensletGrid,
    uv: Float[ArrayLike, "..."],  # (k, 2), validated with a message
    *,
    resample: int | None = None,
    dark: Float[ArrayLike, "H W"] | None = None,
    white: Float[ArrayLike, "H W"] | None = None,
    kernel: str = "bilinear",
) -> tuple[Float[ArrayLike, "k T S"], Float[ArrayLike, "T S 2"]]:
    """Perspective views P_{u,v}[t, s] for arbitrary (sub-pixel) angular coordinates.

    Args:
        raw: raw image (any real dtype: camera counts or float), shape ``grid.image_shape``.
        grid: the lenslet grid.
        uv: (k, 2) angular coordinates (u, v), px from the microimage centre.
        resample: output samples per lenslet along s (default 1 for rectangular, 2 for
            hexagonal lattices, as the paper's 942×628 views).
        dark: dark image subtracted first. white: devignetting white image (see ``decode``).
        kernel: ``"bilinear"`` interpolation at centre + (u, v), or ``"gaussian"``: a normalised
            Gaussian of σ = 0.7 px over the 7×7 pixels around it, the same angular footprint in
            every lenslet (module docstring; for disparity measurement: Fig. 4 pooled std at 0°
            0.32 → 0.18 microlenses), its taps weighted down over the last 1.5 px before half
            the pitch from the lenslet's centre (``_sample.taper_weight``; none from the
            neighbouring microimage). Near the microimage edge a view then looks from inside
            (u, v): ``footprint_uv``.

    Returns:
        ``views`` (k, T, S) with T = n_t, S = resample·n_s, and ``st`` (T, S, 2): view pixel
        [i, j] holds continuous lenslet coordinates (s, t) = (j / resample, i), those of
        ``optics.Lattice.fractional_index`` (x/pitch, y/row spacing, lenslet (0, 0) of a
        rectangular grid at (0, 0); for a hexagonal grid the lenslets of row t sit at
        s + shift(t) and the half-pitch row shift is removed by the resampling). This is the
        (s, t) of ``optics.project`` and of the DLFC calibration.
    """
    uv = jnp.asarray(uv, jnp.float32)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must have shape (k, 2), got {uv.shape}; wrap one view as uv[None]")
    if resample is None:
        resample = 2 if grid.kind == "hexagonal" else 1
    if int(resample) < 1:
        raise ValueError(f"resample must be a positive integer, got {resample}")
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {tuple(KERNELS)}, got {kernel!r}")
    raw, d, w = _prepare(raw, grid, dark, white)
    return _views_kernel(
        raw,
        d,
        w,
        grid.centers,
        uv,
        kind=grid.kind,
        resample=int(resample),
        chunk=_chunk_for(grid, uv.shape[0]),
        kernel=kernel,
        status=grid.status,
        reach=_reach(grid, kernel),
    )


def views_numpy_reference(raw: NumArray, centers: NumArray, uv: NumArray) -> np.ndarray:
    """Straightforward SciPy decoding (``scipy.ndimage.map_coordinates`` per view, order 1, zero
    outside), the independent reference for tests and benchmarks; (k, n_t, n_s)."""
    from scipy import ndimage

    img = np.asarray(raw, np.float32)
    out = np.empty((len(uv), *centers.shape[:2]), np.float32)
    for i, (u, v) in enumerate(np.asarray(uv)):
        coords = [centers[..., 1] + v, centers[..., 0] + u]
        out[i] = ndimage.map_coordinates(img, coords, order=1, mode="grid-constant", cval=0.0)
    return out
