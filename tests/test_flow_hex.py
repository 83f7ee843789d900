"""Hexagonal-lattice cameras: lines of sight on the resampled perspective views of
``lightfield.perspective_views(..., resample=2)`` (view pixel (column, row) = (2·s, t)), checked
against views decoded from a rendered raw image, plus adjointness on the resampled grid."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _helpers import FLOW_ARGS, Blob

from lffsi_jax import lightfield as lf
from lffsi_jax import optics, synth
from lffsi_jax.flow import RayProjector, VolumeGrid, back_project, fit_geometry, forward_project

CAM = optics.crop(optics.imperx_b6620("hexagonal"), 14, 14)
UV = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, -3.0], [-3.0, 3.0], [2.5, 1.5]], np.float32)
POINT = np.array([0.07, -0.04, 6.0], np.float32)
VOXEL = 0.1
IDX = np.array([4, 4, 2])  # voxel (i, j, l) that holds POINT
GRID = VolumeGrid(POINT - VOXEL * IDX, VOXEL, (5, 9, 9))


@pytest.fixture(scope="module")
def decoded():
    white = optics.render_surface(
        CAM, synth.Plate(0.0, synth.UniformTexture()), jax.random.key(0), samples_per_pixel=4
    )
    raw = optics.render_surface(
        CAM,
        synth.Plate(POINT[2], Blob(jnp.asarray(POINT[:2]), 1.2 * float(CAM.object_pitch))),
        jax.random.key(1),
        samples_per_pixel=16,
    )
    grid = lf.fit_grid(np.asarray(white))
    views, _ = lf.perspective_views(raw, grid, UV)  # hexagonal: resample = 2 by default
    (s0, t0), _ = grid.nearest_lenslet(
        CAM.microimage_centers()[0, 0]
    )  # grid index of camera lenslet (0, 0)
    return np.asarray(views), grid, (int(s0), int(t0))


def _centroids(v):
    """Intensity centroids (column, row) of views ``(K, H, W)``, view pixels."""
    rows, cols = np.mgrid[: v.shape[1], : v.shape[2]]
    w = v.sum(axis=(1, 2))
    return np.stack([(v * cols).sum(axis=(1, 2)) / w, (v * rows).sum(axis=(1, 2)) / w], axis=1)


def test_hex_resampled_geometry_matches_decoded_views(decoded):
    views, grid, (s0, t0) = decoded
    assert views.shape == (5, grid.n_t, 2 * grid.n_s)
    geom = fit_geometry(RayProjector(CAM), GRID, UV, views.shape[1:], resample=2)
    # the paraxial ray model is affine per slice for the hexagonal lattice too (float32 rounding)
    assert float(geom.residual) < 1e-3
    pred = np.stack(
        [
            np.asarray(geom.view_coords(k, jnp.asarray(IDX[None, :2], jnp.float32), int(IDX[2]))[0])
            for k in range(len(UV))
        ]
    )
    truth = np.stack(
        [np.asarray(optics.project(CAM, jnp.asarray(POINT), jnp.asarray(q))) for q in UV]
    )
    np.testing.assert_allclose(pred, truth * [2.0, 1.0], atol=2e-3)  # (2·s, t), exact up to float32
    # the spot's centroid in the decoded (resampled) views lies where the geometry puts the voxel:
    # 0.05 lenslet is the decoding bound of test_lightfield_decode (= 0.1 px along the resampled s)
    cen = _centroids(views) - np.array([2 * s0, t0])
    assert np.all(np.abs(cen - pred) <= [0.1, 0.05]), cen - pred
    # forward projection of that single voxel lands on the same place (bilinear footprint)
    vol = jnp.zeros(GRID.shape).at[IDX[2], IDX[1], IDX[0]].set(1.0)
    fp = np.asarray(forward_project(geom, vol))
    np.testing.assert_allclose(_centroids(fp), pred, atol=1e-3)


def test_hex_resampled_adjoint(key):
    geom = fit_geometry(
        RayProjector(CAM),
        GRID,
        UV,
        (CAM.lattice.n_t, 2 * CAM.lattice.n_s),
        resample=2,
        max_uncovered=1.0,
    )
    kx, ky = jax.random.split(key)
    x = jax.random.uniform(kx, GRID.shape)
    y = jax.random.normal(ky, (len(UV), *geom.view_shape))
    lhs, rhs = (
        float(jnp.vdot(forward_project(geom, x), y)),
        float(jnp.vdot(x, back_project(geom, y))),
    )
    # float32 sums of ~2e3 products: bound by 1e-5 of the absolute scale Σ|x||Aᵀy|
    assert abs(lhs - rhs) <= 1e-5 * float(jnp.vdot(jnp.abs(x), back_project(geom, jnp.abs(y))))


def test_resample_must_be_positive_int():
    with pytest.raises(ValueError, match="resample must be a positive integer"):
        fit_geometry(RayProjector(CAM), GRID, UV, (14, 28), resample=0)


@pytest.mark.slow  # ≈ 15 s: MART + PIV compile
def test_cli_flow_hex_resampled_views(tmp_path, capsys):
    from lffsi_jax.cli.main import main
    from lffsi_jax.flow import CallableProjector, particle_views
    from lffsi_jax.io.camera_file import save_camera

    cam = optics.crop(optics.imperx_b6620("hexagonal"), 40, 40)
    save_camera(cam, tmp_path / "camera.toml")
    u = np.array([-4.0, 0.0, 4.0], np.float32)
    uv = np.stack(np.meshgrid(u, u, indexing="xy"), -1).reshape(-1, 2)
    ray = RayProjector(cam)
    resampled = CallableProjector(
        lambda xyz, q: ray(xyz, q) * jnp.array([[2.0, 1.0]])
    )  # view px (2·s, t)
    box = jnp.array([[-2.2, 2.2], [-2.2, 2.2], [-1.2, 1.2]])
    pos = (
        box[None, :, 0]
        + jax.random.uniform(jax.random.key(3), (500, 3)) * (box[:, 1] - box[:, 0])[None]
    )
    shift = np.array([0.3, -0.2, 0.0], np.float32)
    frames = [
        np.asarray(particle_views(resampled, uv, (40, 80), pos + f * shift[None], sigma_px=1.0))
        for f in range(2)
    ]
    np.save(tmp_path / "views.npy", np.stack(frames))
    rc = main(
        [
            "flow",
            str(tmp_path / "views.npy"),
            "--camera",
            str(tmp_path / "camera.toml"),
            "--out",
            str(tmp_path / "out"),
            *FLOW_ARGS,
        ]
    )
    assert rc == 0, capsys.readouterr().err
    import xarray as xr

    ds = xr.open_dataset(tmp_path / "out" / "flow.nc")
    assert int(ds.attrs["view_resample"]) == 2
    # as the rectangular tiny case of test_flow_cli: the centre vector to 0.03 mm (~1/3 voxel)
    c = dict(pair=0, x=1, y=1, z=0)
    np.testing.assert_allclose([float(ds["u"][c]), float(ds["v"][c])], shift[:2], atol=0.03)
    ds.close()
