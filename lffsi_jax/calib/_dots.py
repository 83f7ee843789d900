"""Dot detection in perspective views and the indexing of each dot to its (i, j) grid node.

Robust to what real target images do: a background of exactly 0 or below it (dark-subtracted
float or int16 images), hot and dead pixels, clipped dots, dark dots on a white card, a card
smaller than the field of view, missing dots, an in-plane rotation, a small tilt and lens
distortion. Gaps between microimages are told from dark target pixels by the white image's
views (``lit``), never by the pixel value.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from lffsi_jax._types import FloatLike, NumArray

_PLANE = np.zeros((3, 3, 3), bool)  # in-plane 4-connectivity of a (k, T, S) stack
_PLANE[1] = ndimage.generate_binary_structure(2, 1)
# dark dots: centroid weight of a pixel with signal d above its blob's background d²/(d + _SOFT σ),
# σ the view's noise. The bright card's shot noise is in every window pixel; a pixel within a few
# σ of the card (pure noise, mostly) then weighs ~d²/3σ, not d (RESULTS.md, "Calibration column,
# fifth pass": hex 0.0514 → 0.0483 lenslets, noise-free 0.0462; rect 0.0503 → 0.0492). Bright
# dots keep d: on a dark card it gained nothing on hex views and cost rect 0.0451 → 0.0466.
_SOFT = 3.0
_RING = np.zeros((3, 3, 3), bool)  # the 8 in-plane neighbours
_RING[1] = True
_RING[1, 1, 1] = False


class Dots(NamedTuple):
    """Blobs found in a view stack: view index (m,), centroid (m, 2) in (s, t) lenslets, area
    (m,) px, and per view the dot/background contrast in units of the noise (k,)."""

    view: NumArray
    st: NumArray
    area: NumArray
    contrast: NumArray


def _level(v, lit, q):
    """Per-view percentile ``q`` over the lit pixels, shape (k, 1, 1) (NaN where none is lit)."""
    return np.nanpercentile(np.where(lit, v, np.nan), q, axis=(1, 2), keepdims=True)


def _noise(v, lit, bg, fg):
    """Per-view noise σ (k, 1, 1): 1.48 × the median |difference| of lit neighbours along s, /√2
    (the dot pattern itself barely enters, unlike a MAD about the median); floored at 1e-3 of
    the contrast so that noise-free images work."""
    pair = lit[:, :, 1:] & lit[:, :, :-1]
    d = np.where(pair, np.abs(np.diff(v, axis=2)), np.nan)
    sigma = 1.4826 / np.sqrt(2) * np.nanmedian(d, axis=(1, 2), keepdims=True)
    return np.maximum(np.nan_to_num(sigma), 1e-3 * np.abs(np.nan_to_num(fg - bg))) + 1e-6


def _windows(blobs, labels, st_coords, aspect, grow, ring):
    """Each blob's window and background ring, measured in lenslets, not view pixels.

    (k, T, S) label maps: ``window``, every pixel within ``grow`` lenslets of its nearest blob;
    ``around``, the pixels ``grow`` … ``grow + ring`` lenslets from it. Distances are metric
    (the view's s step and its t step × ``aspect``): on a hexagonal view, resampled at half a
    pitch along s, a count of pixels would make the window half as wide in s as in t (it was:
    1 lenslet in s, 1.7 in t, and the s error 4 % above the t error in pitch units; RESULTS.md
    "Calibration column, fourth pass"). Where two windows would overlap, each pixel belongs to
    the nearer blob (not to the higher label, which cut one side of every contested window).
    """
    o = np.asarray(st_coords[0, 0], np.float64)
    ds = np.asarray(st_coords[0, 1], np.float64) - o if blobs.shape[2] > 1 else np.array([1.0, 0])
    dt = np.asarray(st_coords[1, 0], np.float64) - o if blobs.shape[1] > 1 else np.array([0, 1.0])
    step = (np.hypot(dt[0], aspect * dt[1]), np.hypot(ds[0], aspect * ds[1]))
    far = 2.0 * (grow + ring) + 1.0  # views never share a window
    dist, (iv, it, js) = ndimage.distance_transform_edt(
        ~blobs, sampling=(far, *step), return_indices=True
    )
    near = labels[iv, it, js]
    return np.where(dist <= grow, near, 0), np.where((dist > grow) & (dist <= grow + ring), near, 0)


def _local_background(v, lit, window, around, idx, bg, kk):
    """(k, T, S) background under each blob's ``window``: the median of the lit pixels of its
    ring ``around``; the view's level ``bg`` where the ring has none."""
    ring = np.where(lit, around, 0)
    view = np.rint(ndimage.mean(kk, window, idx)).astype(int)
    local = np.asarray(ndimage.median(v, ring, idx), np.float64)
    fallback = np.asarray(bg, np.float64).reshape(-1)[view]
    level = np.concatenate([[0.0], np.where(np.isfinite(local), local, fallback)])
    return level[window]


def detect_dots(
    views: NumArray,
    st_coords: NumArray,
    *,
    lit: NumArray | None = None,
    dark_dots: bool = False,
    min_area: FloatLike = 3.0,
    max_area_ratio: FloatLike = 6.0,
    min_contrast: FloatLike = 5.0,
    grow: FloatLike = 2.0,
    ring: FloatLike = 2.0,
    aspect: FloatLike = 1.0,
    spike: FloatLike = 0.2,
) -> Dots:
    """Sub-pixel dot centroids in every view at once.

    Per view, over its lit pixels: background = median, dot level = 99.5th percentile, noise
    from neighbour differences. Isolated spikes (a pixel beyond all 8 neighbours by more than
    ``spike`` × the
    contrast and 6 noise σ: hot or dead pixels) are clipped to their neighbours first. Pixels
    above halfway between background and dot level form the blobs (4-connected per view); the
    centroid weights are the values within ``grow`` lenslets of each blob (pixels between two
    blobs go to the nearer) less the blob's own background (the median of the lit ring up to
    ``ring`` lenslets beyond: a card smaller than the view, or uneven light, leaves no pedestal
    under a dot's window), d; for dark dots d² / (d + 3σ) (their windows hold the bright card's
    shot noise; a pixel of pure noise then weighs little).
    Dropped: blobs within 2 px of an unlit pixel or the view border, blobs under ``min_area``
    px or over ``max_area_ratio`` × the view's median blob area (card edges, merged dots), and
    every blob of a view whose contrast is below ``min_contrast`` × the noise.

    Args:
        views: (k, T, S) perspective views (any offset, negatives allowed).
        st_coords: (T, S, 2) their lenslet coordinates (``perspective_views``).
        lit: (k, T, S) bool, True where the microimages are lit (e.g. the white image's views
            above 5 % of their mean); None: every finite pixel.
        dark_dots: dark dots on a bright card (the image is negated).
        aspect: row spacing / pitch (√3/2 hexagonal): the metric size of one t unit in s units,
            which the window and ring are measured in.
    """
    v = np.asarray(views, np.float32)
    if v.ndim != 3 or np.shape(st_coords) != (*v.shape[1:], 2):
        raise ValueError(
            f"need views (k, T, S) and st_coords (T, S, 2), got {v.shape} and {np.shape(st_coords)}"
        )
    lit = np.isfinite(v) & (True if lit is None else np.asarray(lit, bool))
    if dark_dots:
        v = -v
    v = np.where(lit, v, 0.0)
    k = v.shape[0]
    if not lit.any():
        return Dots(np.zeros(0, int), np.zeros((0, 2)), np.zeros(0), np.zeros(k))
    with np.errstate(all="ignore"):
        bg, fg = _level(v, lit, 50), _level(v, lit, 99.5)
        noise = _noise(v, lit, bg, fg)
        hi = ndimage.maximum_filter(np.where(lit, v, -np.inf), footprint=_RING, mode="nearest")
        lo = ndimage.minimum_filter(np.where(lit, v, np.inf), footprint=_RING, mode="nearest")
        step = np.maximum(spike * (fg - bg), 6 * noise)
        v = np.where(lit & (v > hi + step), hi, np.where(lit & (v < lo - step), lo, v))
        bg, fg = _level(v, lit, 50), _level(v, lit, 99.5)
        noise = _noise(v, lit, bg, fg)
    contrast = np.nan_to_num(((fg - bg) / noise).reshape(k))
    good = (contrast > min_contrast).reshape(k, 1, 1)
    bg, fg = np.nan_to_num(bg), np.nan_to_num(fg)
    blobs = (v > bg + 0.5 * (fg - bg)) & lit & good
    labels, n = ndimage.label(blobs, structure=_PLANE)
    if n == 0:
        return Dots(np.zeros(0, int), np.zeros((0, 2)), np.zeros(0), contrast)
    grown, around = _windows(blobs, labels, st_coords, float(aspect), float(grow), float(ring))
    idx = np.arange(1, n + 1)
    kk, ii, jj = np.indices(v.shape, dtype=np.float64)
    level = _local_background(v, lit, grown, around, idx, bg, kk)
    sig = np.clip(v - level, 0, None) * (grown > 0) * lit
    w = sig * sig / (sig + _SOFT * noise) if dark_dots else sig
    sw = ndimage.sum_labels(w, grown, idx)
    ci = ndimage.sum_labels(w * ii, grown, idx) / np.maximum(sw, 1e-12)
    cj = ndimage.sum_labels(w * jj, grown, idx) / np.maximum(sw, 1e-12)
    area = ndimage.sum_labels(np.ones(v.shape), labels, idx)
    view = np.rint(ndimage.sum_labels(kk, labels, idx) / np.maximum(area, 1)).astype(int)
    unlit = ndimage.binary_dilation(~lit, structure=_PLANE, iterations=2)
    unlit[:, [0, -1], :] = True
    unlit[:, :, [0, -1]] = True
    touches = ndimage.maximum(unlit.astype(np.uint8), grown, idx) > 0
    keep = (~touches) & (area >= min_area) & (sw > 0)
    typical = np.zeros(k)
    for i in np.unique(view[keep]):
        typical[i] = np.median(area[keep & (view == i)])
    keep &= area <= max_area_ratio * typical[view]
    o = np.asarray(st_coords[0, 0], np.float64)
    ds = st_coords[0, 1] - o if v.shape[2] > 1 else np.array([1.0, 0.0])
    dt = st_coords[1, 0] - o if v.shape[1] > 1 else np.array([0.0, 1.0])
    st = (
        o[None] + cj[:, None] * ds[None] + ci[:, None] * dt[None]
    )  # the view grid is affine in (j, i)
    return Dots(view[keep], st[keep], area[keep], contrast)


class GridIndex(NamedTuple):
    """Dots of one view on their grid: ``ij`` (m, 2) int node indices (node (0, 0) nearest the
    guess), ``ok`` (m,) bool (on a node, alone there), ``origin`` (2,) lenslets: where node
    (0, 0) lies (fitted), ``offset``: distance guess → node (0, 0) in cells, ``cell``: spacing
    in metric lenslets."""

    ij: NumArray
    ok: NumArray
    origin: NumArray
    offset: float
    cell: float


def _design(ij, quadratic):
    i, j = ij[:, 0].astype(float), ij[:, 1].astype(float)
    cols = [np.ones_like(i), i, j] + ([i * i, i * j, j * j] if quadratic else [])
    return np.stack(cols, axis=1)


def _jacobian(coef, ij, quadratic):
    """(m, 2, 2) d position / d (i, j) of the fitted map at ``ij`` (rows: d/di, d/dj)."""
    jac = np.broadcast_to(coef[1:3], (len(ij), 2, 2)).copy()
    if quadratic:
        i, j = ij[:, 0, None].astype(float), ij[:, 1, None].astype(float)
        jac[:, 0] += 2 * i * coef[3] + j * coef[4]
        jac[:, 1] += i * coef[4] + 2 * j * coef[5]
    return jac


def _fractional(p, ij, coef, quadratic):
    """Continuous grid indices of positions ``p``: one Newton step of the fitted map from ``ij``
    (r = d·J, J rows d/di, d/dj: d = r·J⁻¹, the 2×2 inverse in closed form)."""
    r = p - _design(ij, quadratic) @ coef
    jac = _jacobian(coef, ij, quadratic)
    (a, b), (c, d) = jac[:, 0].T, jac[:, 1].T
    det = a * d - b * c
    det = np.where(
        np.abs(det) > 1e-12 * (np.abs(a * d) + np.abs(b * c) + 1e-30), det, np.inf
    )  # stay put
    return (
        ij + np.stack([r[:, 0] * d - r[:, 1] * c, r[:, 1] * a - r[:, 0] * b], axis=1) / det[:, None]
    )


def _spans(ij, quadratic) -> bool:
    """Whether the nodes ``ij`` determine the map: ≥ 2 (quadratic: 3) distinct i and j, and
    not all on one line."""
    need = 3 if quadratic else 2
    rows = np.unique(ij[:, 0]).size >= need and np.unique(ij[:, 1]).size >= need
    return rows and np.unique(ij[:, 0] - ij[:, 1]).size >= need


def index_grid(
    st: NumArray,
    origin_guess: NumArray,
    sign: FloatLike,
    *,
    aspect: FloatLike = 1.0,
    rounds: int = 4,
    tolerance: FloatLike = 0.3,
) -> GridIndex:
    """Integer grid indices (i, j) of the dots of one view.

    The lattice basis comes from nearest-neighbour vectors (median length, 4-fold circular mean
    of their angles: any in-plane rotation below 45°), oriented so that +i points along
    ``sign``·s (sign = sign of M) and +j is +i turned by +90°. Indices relative to the dot
    nearest the guess are refined by fitting index → position (affine, then quadratic: tilt and
    distortion) and re-rounding ``rounds`` times; node (0, 0) is the node of the fitted map
    nearest ``origin_guess`` (lenslets), whether a dot is there or not. Dots more than
    ``tolerance`` cells from their node, or sharing a node, are not ``ok``.

    Args:
        st: (m, 2) dot centroids, lenslets. aspect: metric size of one t unit in s units (row
            spacing / pitch: 1 rectangular, √3/2 hexagonal).

    Raises:
        ValueError: fewer than 5 dots, or dots that do not form a 2D grid.
    """
    st = np.asarray(st, np.float64)
    m = st.shape[0]
    if m < 5:
        raise ValueError(f"only {m} dots: need at least 5 to find the grid")
    scale = np.array([1.0, aspect])
    p = st * scale
    d, nb = cKDTree(p).query(p, k=5)
    vec = (p[nb[:, 1:]] - p[:, None, :]).reshape(-1, 2)
    a = float(np.median(d[:, 1]))
    if not a > 0:
        raise ValueError("dots coincide: no grid spacing")
    sel = np.abs(d[:, 1:].reshape(-1) - a) < 0.25 * a
    phi = np.angle(np.mean(np.exp(4j * np.arctan2(vec[sel, 1], vec[sel, 0])))) / 4
    phi = max((phi + q * np.pi / 2 for q in range(4)), key=lambda c: sign * np.cos(c))
    basis = a * np.array([[np.cos(phi), np.sin(phi)], [-np.sin(phi), np.cos(phi)]])  # rows e_i, e_j
    guess = np.asarray(origin_guess, np.float64) * scale
    seed = int(np.argmin(np.sum((p - guess) ** 2, axis=1)))
    ij = np.rint((p - p[seed]) @ np.linalg.inv(basis)).astype(int)
    ok = np.ones(m, bool)
    coef, quad = None, False
    for r in range(rounds):
        quad = r > 0 and ok.sum() >= 12 and _spans(ij[ok], True)
        if not _spans(ij[ok], False):
            raise ValueError(f"{int(ok.sum())} dots on the grid do not span two directions")
        coef = np.linalg.lstsq(_design(ij[ok], quad), p[ok], rcond=None)[0]
        if abs(np.linalg.det(coef[1:3])) < 1e-6 * a * a:
            raise ValueError("the dots do not form a 2D grid")
        frac = _fractional(p, ij, coef, quad)
        ij = np.rint(frac).astype(int)
        ok = np.all(np.abs(frac - ij) < tolerance, axis=1)
    node = np.zeros((1, 2), int)
    for _ in range(3):
        g = _fractional(guess[None], node, coef, quad)
        node = np.rint(g).astype(int)
    ij = ij - node
    origin = (_design(node, quad) @ coef)[0] / scale
    key = ij[:, 0] * 100003 + ij[:, 1]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    ok &= counts[inv.reshape(-1)] == 1
    return GridIndex(ij, ok, origin, float(np.linalg.norm(g - node)), a)
