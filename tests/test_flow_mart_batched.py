"""The batched projection of small geometries (``flow/_batched.py``, ``flow/_resample.py``, issue
15.1 sixth and seventh passes: the volume in a de-interleaved layout) against the slice loop (the
same geometry with ``plan=None``) and the static-window resampling against the dense
interpolation matrices."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import lffsi_jax.flow._batched as batched
import lffsi_jax.flow._footprint as footprint
import lffsi_jax.flow._project as project
import lffsi_jax.flow._resample as resample
from lffsi_jax.flow import (
    RayProjector,
    VolumeGrid,
    fit_geometry,
    forward_project,
    mart,
    particle_volume,
)
from lffsi_jax.optics import crop, imperx_b6620

CAM = crop(imperx_b6620(), 32, 24)
U = np.array([-4.0, -2.0, 0.0, 2.0, 4.0], np.float32)
UV = np.stack(np.meshgrid(U, U, indexing="xy"), -1).reshape(-1, 2)  # 25 views
GEOMS = {
    # voxels 3× finer than the footprint cells (3 gather phases, a splat step of 3)
    "fine": fit_geometry(
        RayProjector(CAM),
        VolumeGrid.from_bounds((-1.8, 1.8, -1.4, 1.4, -0.5, 0.5), 0.05),
        UV,
        (24, 32),
    ),
    # wider and deeper than the views see: window starts clipped to the canvas box, voxels
    # outside every view, light lost at the edges
    "wide": fit_geometry(
        RayProjector(CAM),
        VolumeGrid.from_bounds((-2.4, 2.4, -1.8, 1.8, -4.0, 4.0), 0.15),
        UV,
        (24, 32),
        max_uncovered=0.5,
    ),
    # voxels 2× finer than the cells (the layout's 2 planes, 2 gather phases) on a volume wider
    # than the views see: clipped window starts and light lost at the edges
    "edges": fit_geometry(
        RayProjector(CAM),
        VolumeGrid.from_bounds((-2.4, 2.4, -1.8, 1.8, -1.5, 1.5), 0.075),
        UV,
        (24, 32),
        max_uncovered=0.5,
    ),
}


def rel(a, b):
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))


def loop(geom):
    return dataclasses.replace(geom, plan=None)


@pytest.mark.parametrize("name", list(GEOMS))
def test_batched_matches_slice_loop(name, monkeypatch):
    geom = GEOMS[name]
    assert geom.plan is not None and batched.pays(geom.plan, geom.q_shape)
    _, starts = project._fractions(geom.disparity, geom)  # (nz, K, 2) box window starts
    np.testing.assert_array_equal(
        np.swapaxes(np.asarray(starts), 0, 1),
        batched.window_starts(geom.disparity, geom.q_shape, geom.view_shape, geom.canvas_box),
    )
    planes = [lay.planes for lay in geom.plan.layout]
    assert planes == {"fine": [3, 3], "wide": [1, 1], "edges": [2, 2]}[name]  # both layouts
    if name != "fine":  # edges: footprints cut by the views' borders, light lost there
        lead = np.array(geom.q_shape) + 1 - np.array(geom.canvas_box[::2])  # view row 0 in box
        assert (np.asarray(starts) < lead).any()
    vol = jax.random.uniform(jax.random.key(4), geom.vol_shape) ** 8  # sparse, all > 0
    d = geom.disparity[::2]  # a block of 13 views
    fwd = jax.jit(lambda g, e: project.forward_views(g, e, d))
    want = fwd(loop(geom), vol)
    got = fwd(batched.prepared(geom), vol)
    # float32 sums of the same products in another order: ≈ 1e-7 relative measured
    assert rel(got, want) < 1e-6
    # MART's volume in the layout (weights computed in place, not prepared): junk in the
    # padding never reaches a view
    inside = batched.to_layout(geom, jnp.ones(geom.vol_shape)) > 0
    junk = jnp.where(inside, batched.to_layout(geom, vol), 1e3)
    fwd_lay = jax.jit(lambda g, e: project.forward_views(g, e, d, layout=True))
    assert rel(fwd_lay(geom, junk), want) < 1e-6
    views = jax.random.uniform(jax.random.key(1), want.shape)
    fn = lambda e, b: e * jnp.exp(0.3 * b)  # noqa: E731  (the fused MART update)
    back = jax.jit(lambda g, v, e: project.back_slices(g, v, d, fn=fn, volume=e))
    upd_loop = back(loop(geom), views, vol)
    lay_back = jax.jit(lambda g, v, e: project.back_slices(g, v, d, fn=fn, volume=e, layout=True))
    upd = lay_back(batched.prepared(geom), views, junk)
    # the update leaves the padding as it was (the gather writes zeros there)
    np.testing.assert_array_equal(np.asarray(jnp.where(inside, 0.0, upd - junk)), 0.0)
    upd = batched.from_layout(geom, upd)
    assert rel(upd, upd_loop) < 1e-6 and rel(upd, vol) > 1e-3
    if name != "wide":
        return
    monkeypatch.setattr(project, "MAX_VIEWS", 4)  # all views in passes of 4, the last padded
    all_fwd = jax.jit(lambda g, e: project.forward_views(g, e, g.disparity))
    assert rel(all_fwd(geom, vol), all_fwd(loop(geom), vol)) < 1e-6
    ones = all_fwd(geom, jnp.ones(geom.vol_shape))  # the views' borders do cut footprints
    assert float(jnp.sum(ones)) < 0.99 * geom.n_views * np.prod(geom.vol_shape)
    all_back = jax.jit(lambda g, v: project.back_slices(g, v, g.disparity))
    many = jax.random.uniform(jax.random.key(2), (geom.n_views, *geom.view_shape))
    assert rel(all_back(geom, many), all_back(loop(geom), many)) < 1e-6


def test_layout_round_trip():
    geom = GEOMS["edges"]
    vol = jax.random.uniform(jax.random.key(3), geom.vol_shape)
    lay = batched.to_layout(geom, vol)
    assert lay.shape == batched.layout_shape(geom) and lay.size > vol.size
    np.testing.assert_array_equal(np.asarray(batched.from_layout(geom, lay)), np.asarray(vol))
    assert float(jnp.sum(lay)) == pytest.approx(float(jnp.sum(vol)), rel=1e-6)  # zero padding
    lx, _ = geom.plan.layout  # x reversed: voxel 0 sits at the end of the padded axis
    np.testing.assert_array_equal(
        np.asarray(lay[(lx.lo + lx.n - 1) % 2, :, :, :, (lx.lo + lx.n - 1) // 2]),
        np.asarray(resample.to_planes(vol[..., 0], geom.plan.layout[1], 1)),
    )


@pytest.mark.parametrize(
    "name, bounds",
    [("wide", (-2.4, 2.4, -1.8, 1.8, -4.0, 4.0)), ("edges", (-2.4, 2.4, -1.8, 1.8, -1.5, 1.5))],
)
def test_mart_batched_matches_slice_loop(name, bounds):
    geom = GEOMS[name]
    half = jnp.array([bounds[1::2]]) * 0.92
    pos = jax.random.uniform(jax.random.key(7), (60, 3), minval=-1.0, maxval=1.0) * half
    grid = VolumeGrid.from_bounds(bounds, {"wide": 0.15, "edges": 0.075}[name])
    views = forward_project(loop(geom), particle_volume(grid, pos))
    new = mart(geom, views, iterations=8, views_per_block=5, init="uniform")
    old = mart(loop(geom), views, iterations=8, views_per_block=5, init="uniform")
    # issue 15.1's criterion: relative difference < 1e-5 against today's volumes
    assert rel(new.volume, old.volume) < 1e-5, rel(new.volume, old.volume)
    np.testing.assert_allclose(np.asarray(new.error), np.asarray(old.error), rtol=1e-5)
    assert float(old.error[-1]) < 0.7 * float(old.error[0])  # MART did work


def test_moved_linear_map_is_refused():
    geom = GEOMS["fine"]
    moved = eqx.tree_at(lambda g: g.linear, geom, geom.linear * 0.9)
    with pytest.raises(ValueError, match="rebuild the geometry"):
        forward_project(moved, jnp.ones(geom.vol_shape))
    forward_project(loop(moved), jnp.ones(geom.vol_shape))  # the slice loop has no plan


@settings(max_examples=6, deadline=None)
@given(
    a=st.sampled_from([-1.38, -0.7, -0.49, -0.33, 0.33, 0.49, 0.7, 1.0, 1.38]),
    n=st.sampled_from([24, 40]),
    jitter=st.floats(0.0, 0.9),
    axis=st.sampled_from([1, 2]),
)
def test_resample_matches_dense_matrices(a, n, jitter, axis):
    # three slices of slightly different scale and offset, as the depth slices of a geometry
    w = int(np.ceil(abs(a) * 1.02 * (n - 1) + jitter)) + 2
    az = np.float32(a) * np.array([1.0, 1.01, 1.02], np.float32)
    bz = np.where(az < 0, -az * (n - 1), 0.0).astype(np.float32) + np.float32(jitter)
    lay, splat, gather = resample.axis_plans(resample.cells(az, bz, n, w), n, w)
    # |L| ≈ 1/2 and 1/3: de-interleaved planes (contiguous taps); else one plane, strided taps
    assert lay.planes == {0.49: 2, 0.33: 3}.get(abs(a), 1)
    dense = jnp.stack(
        [
            footprint._interp_matrix(jnp.float32(s) * jnp.arange(n) + o, w)
            for s, o in zip(az, bz, strict=True)
        ]
    )  # (3, w, n)
    u = jax.random.uniform(jax.random.key(n), (3, 5, n) if axis == 2 else (3, n, 5))
    q = jax.random.uniform(jax.random.key(w), (3, 5, w) if axis == 2 else (3, w, 5))

    @jax.jit  # one compilation per example (the windows are static)
    def run(u, q, a, b):
        wts = resample.weights(lay, splat, a, b, w, True)
        got = resample.splat(resample.to_planes(u, lay, axis), lay, splat, wts, 0, axis)
        wts = resample.weights(lay, gather, a, b, w, False)
        back = resample.gather(q, lay, gather, wts, 0, axis)
        return got, resample.from_planes(back, lay, axis), back

    got, back, planes = run(u, q, jnp.asarray(az), jnp.asarray(bz))
    if axis == 2:
        want, want_back = jnp.einsum("zmn,zcn->zmc", u, dense), jnp.einsum("zmc,zcn->zmn", q, dense)
    else:
        want, want_back = jnp.einsum("znm,zcn->zcm", u, dense), jnp.einsum("zcm,zcn->znm", q, dense)
    # a voxel's position a·i + b ≈ 50 rounds to 4e-6 (fused multiply-add under jit or not), so
    # a weight may differ by that much from the dense matrix's: atol 2e-5 on sums of a few
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=2e-5)
    np.testing.assert_allclose(np.asarray(back), np.asarray(want_back), rtol=1e-5, atol=2e-5)
    assert rel(got, want) < 1e-5 and rel(back, want_back) < 1e-5
    assert float(jnp.std(got)) > 0.01 and float(jnp.std(back)) > 0.01  # not constants
    # the gather writes nothing to the layout's padding
    inside = resample.to_planes(jnp.ones_like(want_back), lay, axis) > 0
    assert float(jnp.max(jnp.abs(jnp.where(inside, 0.0, planes)))) == 0.0
