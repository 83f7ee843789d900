"""From dot-target perspective views to DLFC correspondences (x, y, z, u, v) → (s, t).

The optical axis fixes the origin: in each depth's most central view the grid node nearest the
image of the axis is (0, 0); in the other views the same node is found where the nominal camera
predicts it moves (its parallax, from ``optics.project``), so every view and depth indexes the
same dot identically, even where that dot is missing.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from lffsi_jax._types import FloatLike, NumArray
from lffsi_jax.calib._dots import detect_dots, index_grid
from lffsi_jax.optics import Camera, project


class Correspondences(NamedTuple):
    """Calibration data: world xyz (n, 3) mm, perspective uv (n, 2) px, image st (n, 2) lenslets."""

    xyz: NumArray
    uv: NumArray
    st: NumArray

    @staticmethod
    def concat(items) -> Correspondences:
        items = list(items)
        return Correspondences(
            *(np.concatenate([getattr(c, f) for c in items]) for f in Correspondences._fields)
        )


def view_grid(radius: FloatLike) -> np.ndarray:
    """Integer perspectives (u, v) with u² + v² ≤ radius² (px), centre first; radius 5 gives 81."""
    r = math.floor(radius)
    uv = np.array(
        [
            (u, v)
            for v in range(-r, r + 1)
            for u in range(-r, r + 1)
            if u * u + v * v <= radius**2 + 1e-9
        ],
        float,
    )
    return uv[np.argsort(np.hypot(uv[:, 0], uv[:, 1]), kind="stable")]


def axis_shift(camera: Camera, z_mm: FloatLike, uv: NumArray) -> np.ndarray:
    """Predicted (s, t) of the on-axis point at depth z, each view minus view (0, 0), lenslets."""
    z, uv = jnp.asarray(z_mm, jnp.float32), jnp.asarray(uv, jnp.float32)
    return np.asarray(_axis_shift(camera, z, uv))


@eqx.filter_jit
def _axis_shift(camera, z, uv):
    pt = jnp.stack([jnp.zeros_like(z), jnp.zeros_like(z), z])
    centre = project(camera, pt, jnp.zeros(2))
    return jax.vmap(lambda u: project(camera, pt, u))(uv) - centre[None, :]


class ViewGeometry(NamedTuple):
    """What indexing needs of the camera and the grid: ``axis_st`` (2,) (s, t) of the optical
    axis in view (0, 0), lenslets; ``sign`` of the magnification (the image of +x points along
    sign·s); ``aspect`` = row spacing / pitch (1 rectangular, √3/2 hexagonal)."""

    axis_st: NumArray
    sign: float
    aspect: float


def view_geometry(camera: Camera, grid) -> ViewGeometry:
    """:class:`ViewGeometry` of a nominal ``camera`` and the fitted lenslet ``grid``, e.g.
    ``depth_correspondences(views, st, uv, z, pitch_mm=1.0, shifts=axis_shift(camera, z, uv),
    **view_geometry(camera, grid)._asdict())``."""
    axis = np.asarray(grid.to_st(camera.sensor_to_pixel(jnp.zeros(2))), np.float64)
    return ViewGeometry(
        axis,
        float(np.sign(camera.magnification)),
        float(camera.lattice.row_spacing / camera.lattice.pitch),
    )


class ViewDiagnostics(NamedTuple):
    """Per view of one target image: ``dots`` (k,) blobs found, ``used`` (k,) dots indexed,
    ``contrast`` (k,) dot/background contrast in noise units, ``reason`` (k,) why a view was
    dropped ("" where used)."""

    dots: NumArray
    used: NumArray
    contrast: NumArray
    reason: tuple[str, ...]


def view_correspondences(
    views: NumArray,
    st_coords: NumArray,
    uv: NumArray,
    z_mm: FloatLike,
    *,
    pitch_mm: FloatLike,
    axis_st: NumArray,
    shifts: NumArray,
    sign: FloatLike,
    aspect: FloatLike = 1.0,
    lit: NumArray | None = None,
    dark_dots: bool = False,
    min_dots: int = 5,
    min_contrast: FloatLike = 5.0,
) -> tuple[Correspondences, ViewDiagnostics]:
    """Correspondences of one target position, and why each dropped view was dropped.

    Args:
        views: (k, T, S) perspective views of the target image; st_coords (T, S, 2) their
            lenslet coordinates; uv (k, 2) their perspectives, px; lit (k, T, S) where the
            microimages are lit (the white image's views; see ``detect_dots``).
        axis_st, sign, aspect: :func:`view_geometry`. shifts: (k, 2) predicted parallax of an
            on-axis point in each view (:func:`axis_shift`).
    """
    k = len(uv)
    dots = detect_dots(
        views, st_coords, lit=lit, dark_dots=dark_dots, min_contrast=min_contrast, aspect=aspect
    )
    counts = np.bincount(dots.view, minlength=k)
    used = np.zeros(k, int)
    reason = [""] * k
    for i in range(k):
        if dots.contrast[i] <= min_contrast:
            reason[i] = (
                f"no dots: contrast {dots.contrast[i]:.1f}× the noise (need {min_contrast:g}×)"
            )
        elif counts[i] < min_dots:
            reason[i] = f"only {counts[i]} dots (need {min_dots})"
    usable = sorted((i for i in range(k) if not reason[i]), key=lambda i: float(np.hypot(*uv[i])))
    # the most central view with a grid is the reference: its node (0, 0) is nearest the axis
    ref, origin_ref = None, axis_st
    out = []
    for i in usable:
        sel = dots.view == i
        guess = origin_ref + shifts[i] - (0.0 if ref is None else shifts[ref])
        try:
            g = index_grid(dots.st[sel], guess, sign, aspect=aspect)
        except ValueError as err:
            reason[i] = f"no grid: {err}"
            continue
        if ref is None:
            ref, origin_ref = i, g.origin
        elif g.offset > 0.35:
            reason[i] = f"grid origin {g.offset:.2f} cells off the predicted parallax"
            continue
        n = int(g.ok.sum())
        if n < min_dots:
            reason[i] = f"only {n} of {counts[i]} dots on the grid (need {min_dots})"
            continue
        used[i] = n
        xyz = np.concatenate([g.ij[g.ok] * pitch_mm, np.full((n, 1), z_mm)], axis=1)
        uvs = np.repeat(uv[i][None], n, 0)
        out.append(Correspondences(xyz.astype(float), uvs, dots.st[sel][g.ok]))
    corr = Correspondences.concat(out) if out else _empty()
    return corr, ViewDiagnostics(counts, used, dots.contrast, tuple(reason))


def _empty() -> Correspondences:
    return Correspondences(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)))


def depth_correspondences(
    views: NumArray,
    st_coords: NumArray,
    uv: NumArray,
    z_mm: FloatLike,
    *,
    pitch_mm: FloatLike,
    axis_st: NumArray,
    shifts: NumArray,
    sign: FloatLike,
    dark_dots: bool = False,
    aspect: FloatLike = 1.0,
    min_dots: int = 5,
    name: str = "target image",
    lit: NumArray | None = None,
) -> Correspondences:
    """:func:`view_correspondences` without the diagnostics.

    Raises:
        ValueError naming ``name`` when no view shows enough dots.
    """
    corr, diag = view_correspondences(
        views,
        st_coords,
        uv,
        z_mm,
        pitch_mm=pitch_mm,
        axis_st=axis_st,
        shifts=shifts,
        sign=sign,
        aspect=aspect,
        lit=lit,
        dark_dots=dark_dots,
        min_dots=min_dots,
    )
    if corr.xyz.shape[0] == 0:
        raise ValueError(
            f"{name}: no dots found (at most {diag.dots.max(initial=0)} blobs in a "
            f"view; need {min_dots}); check the image, the target's "
            "dots = 'bright'/'dark', and the lenslet grid"
        )
    return corr


def view_rows(uv: NumArray, views: NumArray) -> tuple[np.ndarray, np.ndarray]:
    """For each perspective of ``uv`` (n, 2) px, the row of ``views`` (k, 2) px it is (within
    1e-6 px) and whether it is one of them: (n,) int, (n,) bool."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    views = np.asarray(views, np.float64).reshape(-1, 2)
    if not (len(uv) and len(views)):
        return np.zeros(len(uv), int), np.zeros(len(uv), bool)
    d = np.abs(uv[:, None, :] - views[None]).sum(-1)
    idx = np.argmin(d, axis=1)
    return idx, d[np.arange(len(idx)), idx] < 1e-6


def group_by_point(
    corr: Correspondences, uv: NumArray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observations per world point for :func:`triangulate`.

    Returns ``(xyz, st, valid)``: the m distinct points (m, 3) mm, their image positions in the
    k views ``uv`` (m, k, 2) lenslets (NaN where unseen) and the mask (m, k).
    """
    pts, pi = np.unique(np.round(corr.xyz, 9), axis=0, return_inverse=True)
    vi, found = view_rows(corr.uv, uv)
    if not found.all():
        raise ValueError("every observation's uv must be one of the given views")
    st = np.full((len(pts), len(uv), 2), np.nan)
    st[pi.reshape(-1), vi] = corr.st
    return pts, st, np.isfinite(st[..., 0])
