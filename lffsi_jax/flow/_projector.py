"""Projectors (3D point, perspective ``(u, v)`` → lenslet coordinates ``(s, t)``) and the
per-depth line-of-sight geometry the matrix-free MART runs on.

Any projector plugs in: the exact ray model (``RayProjector`` around ``optics.project``) or a
calibration polynomial such as DLFC (``CallableProjector`` around any ``(xyz, uv) -> st``).

``fit_geometry`` samples the projector on every depth slice of a :class:`VolumeGrid` and
factors it as ``[s, t]_k = L_z @ [i, j] + o_{k,z}``: a linear map per slice shared by all
views (magnification, rotation) plus a per-view, per-slice offset (disparity). For the
paraxial ray model this is exact; for a polynomial calibration the largest deviation is
measured and must stay under ``tol`` px, after a smooth per-view warp when the affine map
alone does not (main-lens distortion: ``_rectify.py``). The factorisation is what makes
projection cheap: the voxels of a slice are splatted once onto a view-aligned grid and every
view is a subpixel shift of it (see ``_project.py``).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike, NumArray
from lffsi_jax.flow._batched import BatchPlan, BatchWeights, batch_plan, pays
from lffsi_jax.flow._rectify import ViewWarp, fit_warp
from lffsi_jax.flow._volume import VolumeGrid
from lffsi_jax.optics import Camera, project


@runtime_checkable
class Projector(Protocol):
    """``(xyz: (n, 3) mm, uv: (2,) px from the microimage centre) -> st: (n, 2)`` lenslet units."""

    def __call__(
        self, xyz: Float[ArrayLike, "n 3"], uv: Float[ArrayLike, "2"]
    ) -> Float[ArrayLike, "n 2"]: ...


class RayProjector(eqx.Module):
    """Exact chief-ray projection through a :class:`~lffsi_jax.optics.Camera`."""

    camera: Camera

    def __call__(self, xyz, uv):
        return jax.vmap(project, (None, 0, None))(self.camera, jnp.asarray(xyz), jnp.asarray(uv))


class CallableProjector(eqx.Module):
    """Adapter for a calibration mapping (e.g. a DLFC module): ``fn(xyz, uv) -> st``.

    pointwise: ``fn`` takes one point ``(3,)`` and returns ``(2,)`` (it is vmapped), else it
        takes ``(n, 3)`` and returns ``(n, 2)``.
    """

    fn: object
    pointwise: bool = eqx.field(static=True, default=False)

    def __call__(self, xyz, uv):
        xyz, uv = jnp.asarray(xyz), jnp.asarray(uv)
        if self.pointwise:
            return jax.vmap(self.fn, (0, None))(xyz, uv)
        return self.fn(xyz, uv)


class ViewGeometry(eqx.Module):
    """Factored lines of sight of ``K`` views over a volume (see module docstring).

    linear: ``(nz, 2, 2)`` d(s, t)/d(i, j) per slice (i = x index, j = y index).
    q_offset: ``(nz, 2)`` offset putting a slice's footprint on the grid ``[0, Wq) × [0, Hq)``.
    disparity: ``(K, nz, 2)`` view pixel (s, t) = footprint-grid position + disparity.
    uv: ``(K, 2)`` the perspectives.
    residual: largest deviation of the factored map from the projector, px.
    view_shape ``(n_t, n_s)``, q_shape ``(Hq, Wq)``, vol_shape ``(nz, ny, nx)``: static.
    separable: the linear part is axis-aligned (no lattice rotation), so the voxel → footprint
        splat is a 1-D resampling per axis (faster than a scatter); static.
    taps: ``(along s, along t)`` most voxels depositing on one footprint pixel per axis
        (``⌊2/|L_z|⌋ + 2`` over the slices) for the separable splat, or None (scatter); static.
        Set by ``fit_geometry``; rebuild the geometry when ``linear`` changes.
    warp: the views' smooth warp when the lines of sight are affine only after it
        (``_rectify.py``: MART runs on ``rectify_views(views, warp)``), else None.
    canvas_box: ``(t0, t1, s0, s1)`` part of the projection canvas the footprints reach at these
        disparities (``_project.canvas_box``; None: the whole canvas); static.
    plan: static layout of the batched projection of a small separable geometry
        (``_batched.BatchPlan``; None: the slice loop); static.
    weights: the plan's resampling weights, held by the jitted drivers (``_batched.prepare``);
        None: computed where needed.
    """

    linear: Float[ArrayLike, "nz 2 2"]
    q_offset: Float[ArrayLike, "nz 2"]
    disparity: Float[ArrayLike, "K nz 2"]
    uv: Float[ArrayLike, "K 2"]
    residual: Float[ArrayLike, ""]
    view_shape: tuple[int, int] = eqx.field(static=True)
    q_shape: tuple[int, int] = eqx.field(static=True)
    vol_shape: tuple[int, int, int] = eqx.field(static=True)
    separable: bool = eqx.field(static=True, default=False)
    taps: tuple[int, int] | None = eqx.field(static=True, default=None)
    canvas_box: tuple[int, int, int, int] | None = eqx.field(static=True, default=None)
    warp: ViewWarp | None = None
    plan: BatchPlan | None = eqx.field(static=True, default=None)
    weights: BatchWeights | None = None

    @property
    def n_views(self) -> int:
        return self.disparity.shape[0]

    def view_coords(
        self, k: int, ij: Float[ArrayLike, "n 2"], slice_index: int
    ) -> Float[ArrayLike, "n 2"]:
        """View-pixel (s, t) of voxel indices ``ij`` in slice ``slice_index`` of view ``k``."""
        q = ij @ self.linear[slice_index].T + self.q_offset[slice_index][None, :]
        return q + self.disparity[k, slice_index][None, :]


def _canvas_shape(q_shape, view_shape):
    return view_shape[0] + 2 * q_shape[0] + 2, view_shape[1] + 2 * q_shape[1] + 2


def canvas_box(
    disparity: NumArray, q_shape, view_shape, margin: int = 2
) -> tuple[int, int, int, int]:
    """``(t0, t1, s0, s1)``: the part of the full canvas (view padded by ``Hq + 1``, ``Wq + 1``)
    that the footprints of ``disparity (K, nz, 2)`` reach, widened by ``margin`` px."""
    ch, cw = _canvas_shape(q_shape, view_shape)
    n = np.floor(np.asarray(disparity, np.float64))
    t = np.clip(n[..., 1] + q_shape[0] + 1, 0, view_shape[0] + q_shape[0] + 1)
    s = np.clip(n[..., 0] + q_shape[1] + 1, 0, view_shape[1] + q_shape[1] + 1)
    return (
        max(0, int(t.min()) - margin),
        min(ch, int(t.max()) + q_shape[0] + 1 + margin),
        max(0, int(s.min()) - margin),
        min(cw, int(s.max()) + q_shape[1] + 1 + margin),
    )


def _sample_ij(nx: int, ny: int, n: int = 5) -> np.ndarray:
    i, j = np.meshgrid(np.linspace(0, nx - 1, n), np.linspace(0, ny - 1, n), indexing="xy")
    return np.stack([i.ravel(), j.ravel()], axis=1)


def fit_geometry(
    projector: Projector,
    grid: VolumeGrid,
    uv: Float[ArrayLike, "K 2"],
    view_shape: tuple[int, int],
    *,
    tol: FloatLike = 0.05,
    max_uncovered: FloatLike = 0.05,
    resample: int = 1,
    rectify: bool = True,
) -> ViewGeometry:
    """Sample ``projector`` over ``grid`` for the perspectives ``uv`` and factor it.

    view_shape: ``(n_t, n_s)`` perspective-view size, view pixels.
    tol: allowed deviation of the factored map from the projector, view px; larger raises.
    max_uncovered: allowed fraction of voxels outside every view; larger raises (the
        calibration / field of view does not cover the requested volume).
    resample: view samples per lenslet along s: views from ``lightfield.perspective_views(...,
        resample=r)`` (r = 2 by default for a hexagonal lattice) hold lenslet coordinate
        ``(s, t)`` at view pixel ``(column, row) = (r·s, t)``; the projector's ``(s, t)`` is
        scaled accordingly.
    rectify: when the affine factorisation deviates more than ``tol``, fit a cubic warp of each
        view shared by all slices (``_rectify.fit_warp``, main-lens distortion) and keep the
        geometry if what is left is under ``tol``.
    """
    if int(resample) != resample or resample < 1:
        raise ValueError(
            "resample must be a positive integer (view samples per lenslet along s), "
            f"got {resample}"
        )
    uv = np.asarray(uv, dtype=np.float32).reshape(-1, 2)
    _, ny, nx = grid.shape
    n_t, n_s = (int(v) for v in view_shape)
    ij, st = _samples(projector, grid, uv, resample, 5)
    lin, off, residual = _factor(st, ij)
    warp = None
    if residual > tol and rectify:
        ij, st = _samples(projector, grid, uv, resample, 9)
        target, warp, left = fit_warp(st, lambda x: _predict(*_factor(x, ij)[:2], ij))
        lin, off, _ = _factor(target, ij)
        residual, affine = left, residual
    if residual > tol:
        what = "" if warp is None else f" after a cubic warp of each view (affine: {affine:.3f})"
        raise ValueError(
            f"the projector is not affine per depth slice with a view-independent linear "
            f"part{what}: largest deviation {residual:.3f} px > tol={tol} px; use smaller "
            "volumes/voxel slabs or raise tol"
        )
    corners = np.array([[0, 0], [nx - 1, 0], [0, ny - 1], [nx - 1, ny - 1]], float)
    cq = np.einsum("zcd,md->zmc", lin, corners)  # (nz, 4, 2)
    q_off = -cq.min(axis=1)
    extent = (cq.max(axis=1) - cq.min(axis=1)).max(axis=0)
    q_shape = (int(np.ceil(extent[1])) + 2, int(np.ceil(extent[0])) + 2)
    _check_coverage(lin, off, nx, ny, n_s, n_t, max_uncovered)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    cross = (
        np.abs(lin[:, 0, 1]) * ny + np.abs(lin[:, 1, 0]) * nx
    )  # px moved by the off-diagonal terms
    separable = bool(np.max(cross) < 1e-4)
    taps = (
        tuple(int(np.floor(2.0 / np.min(np.abs(lin[:, k, k])) + 0.02)) + 2 for k in (0, 1))
        if separable
        else None
    )
    disp = off - q_off[None]
    box = canvas_box(disp.astype(np.float32), q_shape, (n_t, n_s))
    plan = batch_plan(lin, q_off, disp, q_shape, grid.shape, (n_t, n_s), box) if separable else None
    return ViewGeometry(
        f32(lin),
        f32(q_off),
        f32(disp),
        f32(uv),
        f32(residual),
        (n_t, n_s),
        q_shape,
        grid.shape,
        separable,
        taps,
        box,
        warp,
        plan if plan is not None and pays(plan, q_shape) else None,
    )


def _samples(projector, grid: VolumeGrid, uv: NumArray, resample: int, n: int):
    """Lateral sample indices ``ij (m, 2)`` (an ``n × n`` grid per slice) and the projector's
    view-pixel positions ``st (K, nz, m, 2)`` of them in every slice, raising when non-finite."""
    nz, ny, nx = grid.shape
    ij = _sample_ij(nx, ny, n)
    pts = np.concatenate(
        [
            np.broadcast_to(ij, (nz, *ij.shape)),
            np.broadcast_to(np.arange(nz)[:, None, None], (nz, ij.shape[0], 1)),
        ],
        axis=-1,
    ).reshape(-1, 3)
    xyz = grid.index_to_world(jnp.asarray(pts, jnp.float32))
    st = jax.jit(jax.vmap(lambda u: projector(xyz, u)))(jnp.asarray(uv))
    st = np.asarray(st, dtype=np.float64).reshape(len(uv), nz, ij.shape[0], 2) * np.array(
        [resample, 1.0]
    )
    if not np.all(np.isfinite(st)):
        raise ValueError(
            "the projector returned non-finite (s, t) for part of the volume: the "
            "calibration does not cover the requested volume"
        )
    return ij, st


def _factor(st: NumArray, ij: NumArray) -> tuple[NumArray, NumArray, float]:
    """``st (K, nz, m, 2)`` ≈ ``lin_z @ ij + off_{k,z}``: ``lin (nz, 2, 2)``, ``off (K, nz, 2)``
    and the largest deviation, px."""
    design = np.concatenate([ij, np.ones((ij.shape[0], 1))], axis=1)  # (m, 3)
    coef = np.einsum("pm,kzmc->kzpc", np.linalg.pinv(design), st)  # (K, nz, 3, 2)
    lin = coef[:, :, :2, :].mean(axis=0).transpose(0, 2, 1)  # (nz, 2, 2): [s,t] = lin @ [i,j]
    off = (st - np.einsum("zcd,md->zmc", lin, ij)[None]).mean(axis=2)  # (K, nz, 2)
    return lin, off, float(np.max(np.abs(st - _predict(lin, off, ij))))


def _predict(lin: NumArray, off: NumArray, ij: NumArray) -> NumArray:
    return np.einsum("zcd,md->zmc", lin, ij)[None] + off[:, :, None, :]


def coverage(geom: ViewGeometry, n: int = 24) -> np.ndarray:
    """Number of views that see each voxel of an ``n × n`` lateral subsample of every slice,
    ``(nz, n·n)`` (0 = seen by no view)."""
    off = np.asarray(geom.q_offset)[None] + np.asarray(geom.disparity)
    _, ny, nx = geom.vol_shape
    return _count(
        np.asarray(geom.linear, float), off, nx, ny, geom.view_shape[1], geom.view_shape[0], n
    )


def _count(lin, off, nx, ny, n_s, n_t, n=24):
    ii, jj = np.meshgrid(np.linspace(0, nx - 1, min(nx, n)), np.linspace(0, ny - 1, min(ny, n)))
    ij = np.stack([ii.ravel(), jj.ravel()], axis=1)
    p = np.einsum("zcd,md->zmc", lin, ij)[None] + off[:, :, None, :]  # (K, nz, m, 2)
    inside = (
        (p[..., 0] >= -0.5)
        & (p[..., 0] <= n_s - 0.5)
        & (p[..., 1] >= -0.5)
        & (p[..., 1] <= n_t - 0.5)
    )
    return inside.sum(axis=0)


def _check_coverage(lin, off, nx, ny, n_s, n_t, max_uncovered):
    count = _count(lin, off, nx, ny, n_s, n_t)
    frac = float(np.mean(count == 0))
    if frac > max_uncovered:
        p = (
            np.einsum("zcd,md->zmc", lin, np.array([[0, 0], [nx - 1, ny - 1]], float))[None]
            + off[:, :, None, :]
        )
        lo, hi = p.min(axis=(0, 1, 2)), p.max(axis=(0, 1, 2))
        raise ValueError(
            "the calibration / camera field of view does not cover the requested volume: "
            f"{100 * frac:.0f} % of the voxels project outside every perspective view (views are "
            f"{n_s}×{n_t} lenslets; the volume spans s ∈ [{lo[0]:.0f}, {hi[0]:.0f}], "
            f"t ∈ [{lo[1]:.0f}, {hi[1]:.0f}]); shrink the volume (--volume) or check the "
            "calibration"
        )
