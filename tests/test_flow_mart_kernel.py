"""The issue-15 projection kernel (block-banded separable splat, canvases cut to the footprint
box, unrolled view loops, per-tap dynamic slices, software-pipelined slice loops, many views in
passes) against the issue-14 kernel kept in ``benchmarks/mart_reference.py``: same projections,
same back projections, same MART volumes."""

from __future__ import annotations

import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lffsi_jax.flow._footprint as footprint
import lffsi_jax.flow._project as project
from lffsi_jax.flow import (
    RayProjector,
    VolumeGrid,
    fit_geometry,
    forward_project,
    mart,
    particle_volume,
    uniform_init,
)
from lffsi_jax.flow._uniform import uniform_sum
from lffsi_jax.optics import crop, imperx_b6620

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import mart_reference as ref

CAM = crop(imperx_b6620(), 32, 24)
U = np.array([-4.0, -2.0, 0.0, 2.0, 4.0], np.float32)
UV = np.stack(np.meshgrid(U, U, indexing="xy"), -1).reshape(-1, 2)  # 25 views
# voxel coarser than the object-space lenslet (|L| > 1: 3 taps) and finer (|L| < 1: more taps)
GEOMS = {
    v: fit_geometry(
        RayProjector(CAM),
        VolumeGrid.from_bounds((-1.8, 1.8, -1.4, 1.4, -2.0, 2.0), v),
        UV,
        (24, 32),
    )
    for v in (0.15, 0.05)
}
# 144 × 144 voxels (4 slices): large enough for the block-banded splat (the paper-size road)
_BIG = crop(imperx_b6620(), 200, 200)
_P = float(_BIG.object_pitch)
GEOMS["banded"] = fit_geometry(
    RayProjector(_BIG),
    VolumeGrid((-71.5 * 1.2 * _P, -71.5 * 1.2 * _P, -1.5), 1.2 * _P, (4, 144, 144)),
    UV[::6],
    (200, 200),
)


def rel(a, b):
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))


@pytest.fixture(scope="module", params=list(GEOMS))
def case(request):
    geom = GEOMS[request.param]
    key = jax.random.key(4)
    vol = jax.random.uniform(key, geom.vol_shape) ** 8  # sparse, particle-like, all voxels > 0
    return geom, vol


def test_projection_matches_reference_kernel(case, monkeypatch):
    geom, vol = case
    assert geom.taps is not None and geom.canvas_box is not None
    assert footprint.banded(geom.vol_shape[1:], geom.taps) == (geom.vol_shape[1] == 144)
    d = geom.disparity[::2]  # a block of views
    want = ref.forward_views(geom, vol, d)
    # float32 sums of the same products in another order: ≈ 1e-7 relative
    assert rel(jax.jit(lambda e: project.forward_views(geom, e, d))(vol), want) < 1e-6
    views = jax.random.uniform(jax.random.key(1), want.shape)
    back = jax.jit(lambda v: project.back_slices(geom, v, d))(views)
    assert rel(back, ref.back_slices(geom, views, d)) < 1e-6
    fn = lambda e, b: e * jnp.exp(0.3 * b)  # noqa: E731  (the MART update, fused per slice)
    upd = jax.jit(lambda v: project.back_slices(geom, v, d, fn=fn, volume=vol))(views)
    assert rel(upd, ref.back_slices(geom, views, d, fn=fn, volume=vol)) < 1e-6
    assert rel(upd, vol) > 1e-3  # the update did change the volume
    monkeypatch.setattr(project, "MAX_VIEWS", 2)  # many views in passes of 2, the last padded
    fwd = jax.jit(lambda e: project.forward_views(geom, e, geom.disparity))(vol)
    assert rel(fwd, ref.forward_views(geom, vol, geom.disparity)) < 1e-6
    all_views = jax.random.uniform(jax.random.key(2), fwd.shape)
    back = jax.jit(lambda v: project.back_slices(geom, v, geom.disparity))(all_views)
    assert rel(back, ref.back_slices(geom, all_views, geom.disparity)) < 1e-6


def test_mart_matches_reference_kernel():
    geom = GEOMS[0.15]
    pos = jax.random.uniform(jax.random.key(7), (60, 3), minval=-1.0, maxval=1.0) * jnp.array(
        [[1.6, 1.2, 1.8]]
    )
    grid = VolumeGrid.from_bounds((-1.8, 1.8, -1.4, 1.4, -2.0, 2.0), 0.15)
    views = forward_project(geom, particle_volume(grid, pos))
    new = mart(geom, views, iterations=4, views_per_block=5, init="uniform")
    old, err = ref.reference_mart(geom, views, 4, 5)
    # issue 15.1's criterion: relative difference < 1e-5 against the issue-14 volumes
    assert rel(new.volume, old) < 1e-5, rel(new.volume, old)
    np.testing.assert_allclose(np.asarray(new.error), np.asarray(err), rtol=1e-5)
    assert float(err[-1]) < 0.7 * float(
        err[0]
    )  # MART did work: the comparison is not of two starts


def test_moved_disparity_is_refused():
    # a volume much smaller than the field of view: the canvas box is a small part of the canvas
    geom = fit_geometry(
        RayProjector(CAM),
        VolumeGrid.from_bounds((-0.5, 0.5, -0.5, 0.5, -1.0, 1.0), 0.1),
        UV,
        (24, 32),
    )
    box, full = geom.canvas_box, project._canvas_shape(geom.q_shape, geom.view_shape)
    assert box[1] - box[0] < full[0] and box[3] - box[2] < full[1]
    forward_project(geom, jnp.ones(geom.vol_shape))  # as fitted: fine
    moved = eqx.tree_at(lambda g: g.disparity, geom, geom.disparity - 6.0)
    with pytest.raises(ValueError, match="rebuild the geometry"):
        forward_project(moved, jnp.ones(geom.vol_shape))


def test_uniform_sum_equals_projection_of_ones():
    # the banded splat's geometry (every voxel in every view) and, on the dense splat, a volume
    # wider and deeper than the views see, so that the sum is not K · n_voxels
    wide = fit_geometry(
        RayProjector(CAM),
        VolumeGrid.from_bounds((-2.4, 2.4, -1.8, 1.8, -4.0, 4.0), 0.15),
        UV,
        (24, 32),
        max_uncovered=0.5,
    )
    for geom in (GEOMS["banded"], wide):
        ones = jnp.ones(geom.vol_shape, jnp.float32)
        want = np.asarray(forward_project(geom, ones), np.float64).sum()  # the kernel's A 1
        got = float(jax.jit(uniform_sum)(geom))
        # same weights summed in another order, float32: ≈ 1e-8 measured
        assert abs(got / want - 1) < 1e-6, (got, want)
    assert want < 0.99 * geom.n_views * ones.size  # the wide case does lose light at the edges
    views = forward_project(wide, jax.random.uniform(jax.random.key(3), wide.vol_shape))
    e0 = uniform_init(wide, views)
    np.testing.assert_allclose(np.asarray(e0), float(jnp.sum(views)) / want, rtol=1e-6)


@pytest.mark.parametrize(
    "w, n, a, b",
    [(65, 128, 0.5, 0.2), (65, 128, -0.5, 63.9), (140, 100, 1.38, 0.0), (140, 100, -1.2, 139.0)],
)
def test_banded_gather_matches_dense_matrices(w, n, a, b):
    # the block-banded gather (voxels finer / coarser than the grid, flipped axes, voxels
    # clipped at the grid's edge) against the dense products with the interpolation matrices
    q = jax.random.uniform(jax.random.key(5), (w, w))
    lin, off = jnp.array([[a, 0.0], [0.0, a]]), jnp.array([b, b])
    assert footprint.banded((n, n), (3, 3))
    got = footprint.gather(q, lin, off, n, n, (3, 3))
    tx, ty = footprint._axis_matrices(lin, off, n, n, q.shape)
    want = (ty.T @ q) @ tx
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)
    assert float(jnp.std(got)) > 0.05  # not a constant (each voxel reads its own cells)
