"""Image/volume deformation by an interpolated displacement predictor (2D and 3D).

* The predictor, known on a regular vector grid, is resampled to any regular set of points
  (every pixel, or the next pass's window centres) by separable 1D interpolation matrices
  (static numpy constants, linear or Keys cubic, linear extrapolation up to one grid spacing
  beyond the ends, constant further out), i.e. one small matrix product per axis instead of a
  gather per pixel.
* Images are sampled at the displaced positions by multilinear, cubic or quintic B-spline
  interpolation (``(order+1)^d`` flat, unchecked gathers per output pixel from a padded
  source, ``padded_source``/``sample_padded``; coordinates beyond the border are clamped to
  it, which keeps every tap inside the pad). B-splines need coefficients, obtained once per
  image by the separable mirror-boundary prefilter (``spline_coefficients``); padding the
  image before the prefilter yields the padded coefficients directly. Interpolating particle
  images of d ≈ 2 px shifts them slightly towards whole pixels; in symmetric deformation the
  two images' errors add, biasing the converged displacement by up to ≈ 0.02 px (cubic, the
  same as OpenPIV's SciPy order-3 deformation) or ≈ 0.008 px (quintic).
* ``deform_pair`` moves both images by ±half the predictor (central/symmetric deformation,
  second-order accurate in time) or only the second image by the whole predictor.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike, NumArray

ORDERS = (1, 3, 5)


def _keys(t, xp=np):  # used for the (smooth) predictor field
    """Keys cubic-convolution weights (a = -0.5) for taps at -1, 0, 1, 2 around ``floor(x)``."""
    t2, t3 = t * t, t * t * t
    return xp.stack(
        [
            -0.5 * t3 + t2 - 0.5 * t,
            1.5 * t3 - 2.5 * t2 + 1.0,
            -1.5 * t3 + 2.0 * t2 + 0.5 * t,
            0.5 * t3 - 0.5 * t2,
        ],
        -1,
    )


def interp_matrix(
    src: NumArray, dst: NumArray, order: int = 1, extend: FloatLike = 1.0
) -> np.ndarray:
    """1D interpolation matrix ``M`` (``len(dst) × len(src)``, float32): ``M @ f(src) ≈ f(dst)``.

    ``src``: increasing, uniformly spaced sample coordinates (px). Destinations up to
    ``extend`` spacings beyond the ends are extrapolated linearly from the two end samples,
    further ones take the value there (so it never runs away). The pixels between the
    outermost window centre and the image border (half a window) need it: with a constant
    end value a disparity or velocity gradient is cut off there, and the border windows read
    a share of the gradient as displacement (Fig. 4, 30° plate at the focal plane: border
    points 1.2–1.7 microlenses off, ≤ 0.3 with linear extrapolation). Order 3 is Keys cubic
    convolution inside, exact for quadratics, and linear fields are reproduced everywhere.
    """
    if order not in (1, 3):
        raise ValueError(
            f"predictor interpolation order must be 1 (linear) or 3 (Keys cubic), got {order!r}"
        )
    if extend < 0:
        raise ValueError(f"extend must be >= 0 grid spacings, got {extend}")
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    n = len(src)
    m = np.zeros((len(dst), n))
    if n == 1:
        m[:, 0] = 1.0
        return m.astype(np.float32)
    s_all = np.clip((dst - src[0]) / (src[1] - src[0]), -extend, n - 1.0 + extend)
    s = np.clip(s_all, 0.0, n - 1.0)
    i0 = np.minimum(np.floor(s).astype(int), n - 2)
    t = s - i0
    rows = np.arange(len(dst))
    if order == 1:
        np.add.at(m, (rows, i0), 1.0 - t)
        np.add.at(m, (rows, i0 + 1), t)
    else:
        # Keys cubic; ghost samples beyond the ends are linear extrapolations
        # (f[-1] = 2 f[0] - f[1], f[n] = 2 f[n-1] - f[n-2]), so linear fields are reproduced.
        w = _keys(t)
        for j in range(4):
            idx = i0 + j - 1
            for ghost, edge, inner in ((-1, 0, 1), (n, n - 1, n - 2)):
                g = idx == ghost
                np.add.at(m, (rows[g], np.full(g.sum(), edge)), 2.0 * w[g, j])
                np.add.at(m, (rows[g], np.full(g.sum(), inner)), -w[g, j])
            ok = (idx >= 0) & (idx < n)
            np.add.at(m, (rows[ok], idx[ok]), w[ok, j])
    lo, hi = s_all < 0.0, s_all > n - 1.0
    m[lo | hi] = 0.0
    m[lo, 0], m[lo, 1] = 1.0 - s_all[lo], s_all[lo]
    m[hi, n - 1], m[hi, n - 2] = s_all[hi] - n + 2.0, n - 1.0 - s_all[hi]
    return m.astype(np.float32)


@eqx.filter_jit
def resample(
    field: Float[ArrayLike, "*grid c"], mats: Sequence[Float[ArrayLike, "_ _"]]
) -> Float[ArrayLike, "*out c"]:
    """Separable resampling: ``mats[k]`` (``out_k × grid_k``) maps axis ``k`` of ``field``."""
    out = field
    for k, m in enumerate(mats):
        out = jnp.moveaxis(jnp.tensordot(jnp.asarray(m), out, axes=([1], [k])), 0, k)
    return out


def _beta(n: int, x: NumArray) -> np.ndarray:
    """Centred B-spline of degree ``n`` (float64, truncated-power form)."""
    from math import comb, factorial

    x = np.asarray(x, np.float64)
    return sum(
        (-1) ** j * comb(n + 1, j) * np.maximum(x + (n + 1) / 2 - j, 0.0) ** n for j in range(n + 2)
    ) / factorial(n)


@functools.cache
def _tap_polys(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Tap offsets (relative to ``floor(x)``) and the polynomial (in ``t = x - floor(x)``,
    highest power first) giving each tap's weight ``β_n(t - offset)``."""
    offs = np.arange(-((n - 1) // 2), (n + 1) // 2 + 1)
    ts = np.linspace(0.0, 1.0, n + 1)
    polys = np.stack([np.polyfit(ts, _beta(n, ts - o), n) for o in offs])
    return offs, polys


@functools.cache
def _prefilter_taps(n: int) -> np.ndarray:
    """Symmetric, truncated inverse of the sampled B-spline (interpolation prefilter)."""
    size = 512
    k = np.fft.fftfreq(size) * size
    kernel = _beta(n, k)  # sampled B-spline, circular
    h = np.real(np.fft.ifft(1.0 / np.fft.fft(kernel)))
    h = np.fft.fftshift(h)
    centre = size // 2
    half = int(np.max(np.nonzero(np.abs(h) > 1e-7 * np.abs(h).max())[0]) - centre)
    return h[centre - half : centre + half + 1].astype(np.float32)


@eqx.filter_jit
def spline_coefficients(image: Float[ArrayLike, "..."], order: int = 3) -> Float[ArrayLike, "..."]:
    """B-spline coefficients of degree ``order`` (3 or 5) of ``image`` over all axes, mirror
    boundary (as SciPy's ``spline_filter(mode="mirror")``): the separable inverse of the sampled
    B-spline, truncated where its taps fall below 1e-7 (|k| <= 12 cubic, <= 19 quintic)."""
    if order not in (3, 5):
        raise ValueError(f"spline order must be 3 or 5, got {order!r}")
    return _coefficients(image.astype(jnp.float32), order)


def _weights(t: Float[ArrayLike, "..."], order: int) -> Float[ArrayLike, "... taps"]:
    _, polys = _tap_polys(order)
    out = []
    for poly in polys:
        w = jnp.full_like(t, float(poly[0]))
        for coef in poly[1:]:
            w = w * t + float(coef)
        out.append(w)
    return jnp.stack(out, -1)


def tap_pad(order: int) -> int:
    """Border (px) a sampled array needs for interpolation of ``order`` (``padded_source``)."""
    offs, _ = _tap_polys(order)
    return int(np.max(np.abs(offs)))


def padded_source(
    image: Float[ArrayLike, "..."], order: int, *, prefiltered: bool = False
) -> Float[ArrayLike, "..."]:
    """What ``warp`` samples: the image (order 1, edge-padded) or its B-spline coefficients
    (mirror-padded: the coefficients of the mirrored signal), padded by ``tap_pad(order)``.

    Padding before the prefilter gives the padded coefficients in one go (the filter runs on
    the padded image, whose mirror extension is the same signal)."""
    pad = tap_pad(order)
    img = image.astype(jnp.float32)
    if order == 1:
        return jnp.pad(img, pad, mode="edge")
    if prefiltered:
        return jnp.pad(img, pad, mode="reflect")
    return _coefficients(img, order, pad)


def _coefficients(c, order: int, extra: int = 0):
    """Mirror-boundary prefilter of all axes; the result keeps ``extra`` px of mirrored border."""
    h = _prefilter_taps(order)
    half = len(h) // 2
    for ax in range(c.ndim):
        n = c.shape[ax]
        if n <= half:
            raise ValueError(
                f"order-{order} interpolation needs > {half} samples per axis; "
                f"axis {ax} has {n}: use order=1"
            )
    if extra and min(c.shape) <= half + extra:  # too small to pad first: pad the coefficients
        return jnp.pad(_coefficients(c, order), extra, mode="reflect")
    # one reflect pad of every axis; filtering an axis consumes its `half` px of the pad
    p = jnp.pad(c, half + extra, mode="reflect")
    for ax in range(c.ndim):
        n = c.shape[ax] + 2 * extra
        out = 0.0
        for j, hj in enumerate(h):
            out = out + float(hj) * lax.slice_in_dim(p, j, j + n, axis=ax)
        p = out
    return p


def sample_padded(
    p: Float[ArrayLike, "..."],
    shape: tuple[int, ...],
    coords: Float[ArrayLike, "d ..."] | Sequence[Float[ArrayLike, "..."]],
    order: int,
) -> Float[ArrayLike, "..."]:
    """``warp`` from ``padded_source(image, order)`` (``shape``: the unpadded image shape)."""
    ndim = len(shape)
    offs, _ = _tap_polys(order)
    pad = tap_pad(order)
    strides = np.cumprod((1, *p.shape[::-1]))[:-1][::-1]
    flat = p.reshape(-1)
    base = 0
    wts = []
    for k in range(ndim):
        # NaN -> 0 and clamping keep every tap inside the padded array (unchecked gathers below)
        x = jnp.clip(jnp.where(jnp.isnan(coords[k]), 0.0, coords[k]), 0.0, shape[k] - 1.0)
        f = jnp.floor(x)
        base = base + (f.astype(jnp.int32) + pad) * int(strides[k])
        wts.append(_weights(x - f, order))
    dnums = lax.GatherDimensionNumbers(
        offset_dims=(), collapsed_slice_dims=(0,), start_index_map=(0,)
    )

    def tap(off):
        return lax.gather(
            flat, (base + off)[..., None], dnums, (1,), mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS
        )

    def nested(k, off):  # separable sum, innermost axis last: fewer weight products
        out = 0.0
        for j, o in enumerate(offs):
            o_k = off + int(o) * int(strides[k])
            term = tap(o_k) if k == ndim - 1 else nested(k + 1, o_k)
            out = out + wts[k][..., j] * term
        return out

    return nested(0, 0)


@eqx.filter_jit
def warp(
    image: Float[ArrayLike, "..."],
    coords: Float[ArrayLike, "d ..."],
    order: int = 3,
    *,
    prefiltered: bool = False,
) -> Float[ArrayLike, "..."]:
    """Sample ``image`` at fractional pixel coordinates ``coords`` (``(ndim, *out)``, array-axis
    order); coordinates are clamped to the image, so the border value continues beyond it.

    order: 1 (multilinear), 3 (cubic) or 5 (quintic B-spline); for 3 and 5 pass
    ``prefiltered=True`` with ``spline_coefficients(image, order)`` to reuse the coefficients
    across calls. Exact at integer coordinates for every order.
    """
    if order not in ORDERS:
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
    ndim = image.ndim
    if coords.shape[0] != ndim:
        raise ValueError(
            f"coords must have shape ({ndim}, ...) for a {ndim}-D image, got {coords.shape}"
        )
    p = padded_source(image, order, prefiltered=prefiltered)
    return sample_padded(p, image.shape, coords.astype(jnp.float32), order)


def pixel_coords(shape: tuple[int, ...]) -> list[np.ndarray]:
    """Per-axis pixel-index coordinates of an array of ``shape``."""
    return [np.arange(n, dtype=np.float64) for n in shape]


@eqx.filter_jit
def deform_pair(
    img_a: Float[ArrayLike, "*shape"],
    img_b: Float[ArrayLike, "*shape"],
    disp: Float[ArrayLike, "*shape ndim"],
    *,
    order: int = 3,
    symmetric: bool = True,
    prefiltered: bool = False,
) -> tuple[Float[ArrayLike, "*shape"], Float[ArrayLike, "*shape"]]:
    """Deform the pair by the per-pixel predictor ``disp`` (px, array-axis order).

    symmetric: ``a'(x) = a(x - d/2)``, ``b'(x) = b(x + d/2)``; otherwise ``a' = a``,
    ``b'(x) = b(x + d)``. A perfect predictor leaves ``a'`` and ``b'`` identical.
    prefiltered: ``img_a``/``img_b`` are already ``spline_coefficients`` (order 3 only); the
    undeformed ``a'`` of the non-symmetric mode is then resampled at the pixel grid.
    """
    ndim = img_a.ndim
    if img_b.shape != img_a.shape or disp.shape != (*img_a.shape, ndim):
        raise ValueError(
            f"shapes must be a, b: {img_a.shape} and disp: {(*img_a.shape, ndim)}; "
            f"got {img_b.shape} and {disp.shape}"
        )
    if prefiltered and order > 1:
        pa, pb = (
            jnp.pad(x.astype(jnp.float32), tap_pad(order), mode="reflect") for x in (img_a, img_b)
        )
    else:
        pa, pb = padded_source(img_a, order), padded_source(img_b, order)
    return deform_padded(
        pa,
        pb,
        img_a.shape,
        jnp.moveaxis(disp, -1, 0),
        order=order,
        symmetric=symmetric,
        keep_a=img_a.astype(jnp.float32) if not (prefiltered and order > 1) else None,
    )


def deform_padded(
    pa, pb, shape: tuple[int, ...], disp, *, order: int, symmetric: bool, keep_a=None
):
    """``deform_pair`` from ``padded_source`` arrays, with the displacement component-first
    (``(ndim, *shape)``, or a sequence of ``ndim`` arrays of ``shape``); ``keep_a``: the
    undeformed ``a'`` of the non-symmetric mode (else it is resampled from ``pa`` at the pixels)."""
    ndim = len(shape)
    grid = [lax.broadcasted_iota(jnp.float32, shape, k) for k in range(ndim)]
    if symmetric:
        return (
            sample_padded(pa, shape, [grid[k] - 0.5 * disp[k] for k in range(ndim)], order),
            sample_padded(pb, shape, [grid[k] + 0.5 * disp[k] for k in range(ndim)], order),
        )
    a = keep_a if keep_a is not None else sample_padded(pa, shape, grid, order)
    return a, sample_padded(pb, shape, [grid[k] + disp[k] for k in range(ndim)], order)
