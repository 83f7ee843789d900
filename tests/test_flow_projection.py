"""Lines of sight: factored geometry vs the exact ray model, adjointness of forward/back
projection, an independent numpy reference of the operator, coverage and bad-input errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lffsi_jax.flow import (
    CallableProjector,
    RayProjector,
    VolumeGrid,
    back_project,
    fit_geometry,
    forward_project,
)
from lffsi_jax.optics import crop, imperx_b6620, project

CAM = crop(imperx_b6620(), 32, 24)
UV = np.array([[u, v] for v in (-4.0, 0.0, 4.0) for u in (-4.0, 0.0, 4.0)], np.float32)
GRID = VolumeGrid.from_bounds((-2.0, 2.0, -1.5, 1.5, -3.0, 3.0), 0.12)
GEOM = fit_geometry(RayProjector(CAM), GRID, UV, (24, 32))


def test_factored_geometry_matches_ray_model(rng):
    # the paraxial model is exactly affine per slice with a view-independent linear part, so the
    # only deviation is float32 rounding of s ~ 30 (≈ 1e-5 px); 1e-3 px leaves a wide margin
    nz, ny, nx = GRID.shape
    ij = rng.uniform(0, [nx - 1, ny - 1], (50, 2)).astype(np.float32)

    @jax.jit
    def both(k, layer):
        xyz = GRID.index_to_world(jnp.concatenate([ij, jnp.full((50, 1), 1.0) * layer], axis=1))
        want = jax.vmap(project, (None, 0, None))(CAM, xyz, jnp.asarray(UV)[k])
        q = ij @ GEOM.linear[layer].T + GEOM.q_offset[layer][None, :]
        return q + GEOM.disparity[k, layer][None, :], want

    for k in (0, 4, 8):
        for layer in (0, nz // 2, nz - 1):
            got, want = both(k, layer)
            np.testing.assert_allclose(got, want, atol=1e-3)
    assert float(GEOM.residual) < 1e-3


@given(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([1.0, 1e3]))
def test_forward_back_adjoint(seed, scale):
    kx, ky = jax.random.split(jax.random.key(seed))
    x = scale * jax.random.uniform(kx, GRID.shape)
    y = jax.random.normal(ky, (9, 24, 32))
    lhs = float(jnp.vdot(forward_project(GEOM, x), y))
    rhs = float(jnp.vdot(x, back_project(GEOM, y)))
    # float32 sums of ~2e5 products with random signs: relative rounding ~ 1e-6·√n ≈ 5e-4 of the
    # absolute sum Σ|x||Aᵀy|; bound the difference by 1e-5 of that absolute scale
    scale_abs = float(jnp.vdot(jnp.abs(x), back_project(GEOM, jnp.abs(y))))
    assert abs(lhs - rhs) <= 1e-5 * scale_abs


def _numpy_forward(lin, qoff, disp, vol, view_shape):
    """Independent reference: loop over voxels, two bilinear stages, in float64."""
    nz, ny, nx = vol.shape
    nt, ns = view_shape
    out = np.zeros((disp.shape[0], nt, ns))
    for layer in range(nz):
        for j in range(ny):
            for i in range(nx):
                q = lin[layer] @ np.array([i, j], float) + qoff[layer]
                x0, y0 = np.floor(q)
                fx, fy = q - (x0, y0)
                for k in range(disp.shape[0]):
                    for a, wa in ((0, 1 - fx), (1, fx)):
                        for b, wb in ((0, 1 - fy), (1, fy)):
                            p = np.array([x0 + a, y0 + b]) + disp[k, layer]
                            p0 = np.floor(p)
                            f = p - p0
                            for c, wc in ((0, 1 - f[0]), (1, f[0])):
                                for e, we in ((0, 1 - f[1]), (1, f[1])):
                                    s_, t_ = int(p0[0]) + c, int(p0[1]) + e
                                    if 0 <= s_ < ns and 0 <= t_ < nt:
                                        out[k, t_, s_] += wa * wb * wc * we * vol[layer, j, i]
    return out


def test_forward_matches_numpy_reference(rng):
    grid = VolumeGrid.from_bounds((-0.5, 0.5, -0.4, 0.4, -2.0, 2.0), 0.2)
    geom = fit_geometry(RayProjector(CAM), grid, UV[[0, 4, 8]], (24, 32))
    assert geom.separable  # ray model, unrotated lattice: the dense-product path
    vol = rng.uniform(size=grid.shape).astype(np.float32)
    ref = _numpy_forward(
        np.asarray(geom.linear, float),
        np.asarray(geom.q_offset, float),
        np.asarray(geom.disparity, float),
        vol.astype(float),
        (24, 32),
    )
    got = np.asarray(forward_project(geom, jnp.asarray(vol)))
    # float32 vs float64 accumulation of ≤ 100 terms of size ≤ 1: ~1e-5 absolute
    np.testing.assert_allclose(got, ref, atol=1e-4)


def test_rotated_lattice_scatter_path_matches_numpy_reference(rng):
    # a lattice rotated by 0.1 rad: the linear part is not axis-aligned, so the voxel splat takes
    # the scatter path; same independent reference and the same adjointness
    c, s_ = np.cos(0.1), np.sin(0.1)

    def fn(p, uv):
        x, y = 6.0 * (c * p[0] - s_ * p[1]), 6.0 * (s_ * p[0] + c * p[1])
        return jnp.stack([16 + x + 0.3 * uv[0] * p[2], 12 + y + 0.3 * uv[1] * p[2]])

    grid = VolumeGrid.from_bounds((-0.5, 0.5, -0.4, 0.4, -1.0, 1.0), 0.2)
    geom = fit_geometry(CallableProjector(fn, pointwise=True), grid, UV[[0, 4, 8]], (24, 32))
    assert not geom.separable
    vol = rng.uniform(size=grid.shape).astype(np.float32)
    ref = _numpy_forward(
        np.asarray(geom.linear, float),
        np.asarray(geom.q_offset, float),
        np.asarray(geom.disparity, float),
        vol.astype(float),
        (24, 32),
    )
    np.testing.assert_allclose(forward_project(geom, jnp.asarray(vol)), ref, atol=1e-4)
    y = jnp.asarray(rng.normal(size=(3, 24, 32)), jnp.float32)
    lhs, rhs = (
        jnp.vdot(forward_project(geom, jnp.asarray(vol)), y),
        jnp.vdot(vol, back_project(geom, y)),
    )
    np.testing.assert_allclose(lhs, rhs, rtol=1e-5)  # ~200 terms in float32


def test_single_voxel_centroid_is_its_projection():
    # both bilinear stages preserve the first moment, so the centroid of a voxel's footprint
    # is exactly its projected position (up to float32 rounding ~1e-5 px)
    vol = jnp.zeros(GRID.shape).at[10, 7, 13].set(1.0)
    views = forward_project(GEOM, vol)
    t, s = jnp.meshgrid(jnp.arange(24.0), jnp.arange(32.0), indexing="ij")
    xyz = GRID.index_to_world(jnp.array([13.0, 7.0, 10.0]))
    for k in range(9):
        w = views[k] / jnp.sum(views[k])
        np.testing.assert_allclose(
            [jnp.sum(w * s), jnp.sum(w * t)], project(CAM, xyz, UV[k]), atol=1e-3
        )
        np.testing.assert_allclose(jnp.sum(views[k]), 1.0, atol=1e-5)  # weights sum to 1 inside


def test_dlfc_adapter_pointwise_and_batched():
    fn = lambda p, uv: jnp.stack(  # noqa: E731
        [10 + 3 * p[0] + 0.2 * uv[0] * p[2], 8 + 3 * p[1] + 0.2 * uv[1] * p[2]]
    )
    g1 = fit_geometry(CallableProjector(fn, pointwise=True), GRID, UV, (24, 32))
    g2 = fit_geometry(CallableProjector(jax.vmap(fn, (0, None))), GRID, UV, (24, 32))
    np.testing.assert_allclose(g1.disparity, g2.disparity, atol=1e-5)
    # affine in (x, y) per slice: s = 10 + 3x + 0.2 u z exactly → linear part 3·voxel px/voxel
    np.testing.assert_allclose(g1.linear[:, 0, 0], 3 * 0.12, rtol=1e-5)


def test_nonaffine_calibration_is_rejected():
    # a bend that changes with depth: no warp of the views (shared by all slices) removes it
    fn = lambda p, uv: jnp.stack(  # noqa: E731
        [16 + 3 * p[0] + 0.5 * p[0] ** 2 * p[2], 12 + 3 * p[1] + 0.1 * uv[1]]
    )
    with pytest.raises(ValueError, match=r"not affine per depth slice.*after a cubic warp"):
        fit_geometry(CallableProjector(fn, pointwise=True), GRID, UV, (24, 32))
    # a depth-independent bend is a warp of the views: rectified (tests/test_flow_rectify.py)
    bend = lambda p, uv: jnp.stack([16 + 3 * p[0] + 0.5 * p[0] ** 2, 12 + 3 * p[1] + 0.1 * uv[1]])  # noqa: E731
    proj = CallableProjector(bend, pointwise=True)
    with pytest.raises(ValueError, match="linear part: largest deviation"):
        fit_geometry(proj, GRID, UV, (24, 32), rectify=False)
    geo = fit_geometry(proj, GRID, UV, (24, 32))
    assert geo.warp is not None and float(geo.residual) < 1e-3


def test_volume_outside_field_of_view_is_rejected():
    far = VolumeGrid.from_bounds((20.0, 24.0, -1.0, 1.0, -1.0, 1.0), 0.2)
    with pytest.raises(ValueError, match="does not cover the requested volume"):
        fit_geometry(RayProjector(CAM), far, UV, (24, 32))
    nan = CallableProjector(lambda p, uv: jnp.full(2, jnp.nan), pointwise=True)
    with pytest.raises(ValueError, match="does not cover"):
        fit_geometry(nan, GRID, UV, (24, 32))


def test_shape_errors():
    with pytest.raises(ValueError, match="does not match"):
        forward_project(GEOM, jnp.zeros((3, 4, 5)))
    with pytest.raises(ValueError, match=r"\(K, n_t, n_s\)"):
        back_project(GEOM, jnp.zeros((8, 24, 32)))
    with pytest.raises(ValueError, match="bounds"):
        VolumeGrid.from_bounds((1.0, 0.0, 0.0, 1.0, 0.0, 1.0), 0.1)


def test_dlfc_calibration_plugs_in():
    # the calibration route: fit a 3rd-order DLFC polynomial to ray-model correspondences, use it as
    # the projector, and compare the resulting lines of sight with the ray model's
    from lffsi_jax.calib import fit_dlfc

    g = (
        np.stack(
            np.meshgrid(
                np.linspace(-2.2, 2.2, 7),
                np.linspace(-1.7, 1.7, 7),
                np.linspace(-3.2, 3.2, 7),
                indexing="ij",
            ),
            -1,
        )
        .reshape(-1, 3)
        .astype(np.float32)
    )
    u5 = np.arange(-4.0, 5.0, 2.0, dtype=np.float32)  # an order-3 fit needs ≥ 4 distinct u and v
    uv5 = np.stack(np.meshgrid(u5, u5, indexing="xy"), -1).reshape(-1, 2)
    xyz = np.repeat(g, len(uv5), axis=0)
    uv = np.tile(uv5, (len(g), 1))
    st_ = jax.vmap(project, (None, 0, 0))(CAM, jnp.asarray(xyz), jnp.asarray(uv))
    dlfc, _ = fit_dlfc(xyz, uv, np.asarray(st_), order=3)
    grid = VolumeGrid.from_bounds((-2.0, 2.0, -1.5, 1.5, -3.0, 3.0), 0.5)  # few slices: fast
    geom = fit_geometry(CallableProjector(dlfc, pointwise=True), grid, UV, (24, 32))
    ray = fit_geometry(RayProjector(CAM), grid, UV, (24, 32))
    # a cubic fits the thin-lens (rational in z) map to ~1e-3 lenslets over ±3 mm, so the lines of
    # sight agree with the ray model's to well under the 0.05 px tolerance
    np.testing.assert_allclose(geom.disparity, ray.disparity, atol=0.01)
    np.testing.assert_allclose(geom.linear, ray.linear, atol=1e-3)
    assert float(geom.residual) < 0.01
