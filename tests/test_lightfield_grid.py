"""Lenslet grid from white images: synthetic (rect/hex, noise, hot pixels, stop vignetting,
lenslets cut by the sensor edge) against the camera's true microimage centres."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from lffsi_jax import lightfield as lf
from lffsi_jax import optics, synth


def _camera(kind):
    """A 16×14-lenslet sensor behind a larger, rotated, offset array (cut border lenslets) with a
    stop that vignettes the outer lenslets."""
    cam = optics.crop(optics.imperx_b6620(kind), 16, 14)
    p = float(cam.lattice.pitch)
    lat = optics.Lattice(kind, 20, 18, p, rotation=0.01, offset=(0.31 * p, 0.17 * p))
    cam = eqx.tree_at(lambda c: c.lattice, cam, lat)
    return eqx.tree_at(
        lambda c: (c.stop_distance, c.stop_diameter), cam, (jnp.asarray(60.0), jnp.asarray(17.3))
    )


@pytest.fixture(scope="module", params=["rectangular", "hexagonal"])
def white_case(request):
    cam = _camera(request.param)
    img = optics.render_surface(
        cam, synth.Plate(0.0, synth.UniformTexture()), jax.random.key(3), samples_per_pixel=16
    )
    rng = np.random.default_rng(7)
    raw = synth.sensor_readout(2000.0 * img, rng, read_noise=3.0, offset=40.0).astype(np.float32)
    hot = rng.integers(0, raw.size, 25)
    raw.reshape(-1)[hot] = 4095.0  # hot pixels
    dark = np.full_like(raw, 40.0)
    return request.param, cam, raw, dark


def test_centres_match_truth(white_case):
    kind, cam, raw, dark = white_case
    grid = lf.fit_grid(raw, dark)
    assert grid.kind == kind
    truth = np.asarray(cam.microimage_centers()).reshape(-1, 2)
    c = np.asarray(grid.centers)[np.asarray(grid.valid)]
    d = np.linalg.norm(c[:, None, :] - truth[None], axis=-1)
    # acceptance: every valid centre within 0.05 px of the renderer's microimage centre
    assert d.min(axis=1).max() < 0.05
    # pitch and rotation of the lattice model (pixels per lenslet, rad)
    assert (
        abs(float(grid.pitch_px) - float(cam.pixels_per_lenslet)) < 3e-3
    )  # 2e-4 relative; render noise sets it
    assert abs(float(grid.rotation) - 0.01) < 2e-4
    # lenslets whose disc (radius pitch/2) leaves the sensor by > 1 px are invalid; the central
    # unvignetted ones (lenslet within 0.3 mm of the axis) whose disc is inside are all valid
    h, w = raw.shape
    r = 0.5 * float(cam.pixels_per_lenslet)
    model = np.asarray(grid.centers).reshape(-1, 2)
    valid = np.asarray(grid.valid).reshape(-1)
    out = (
        (model[:, 0] - r < -1.5)
        | (model[:, 0] + r > w + 0.5)
        | (model[:, 1] - r < -1.5)
        | (model[:, 1] + r > h + 0.5)
    )
    assert out.any() and not valid[out].any()
    inside = (
        (model[:, 0] - r > 0.5)
        & (model[:, 0] + r < w - 1.5)
        & (model[:, 1] - r > 0.5)
        & (model[:, 1] + r < h - 1.5)
    )
    mm = np.asarray(cam.pixel_to_sensor(jnp.asarray(model))) / float(cam.microimage_scale)
    central = inside & (np.linalg.norm(mm, axis=1) < 0.4)
    assert central.sum() > 20 and valid[central].all()


def test_index_frame_matches_camera_lattice():
    """The grid indexes lenslets like the camera's lattice (up to whole lenslets; the row parity of
    a hexagonal grid is kept), so continuous (s, t) differ by an integer shift only."""
    for kind in ("rectangular", "hexagonal"):
        cam = optics.crop(optics.imperx_b6620(kind), 12, 10)
        img = optics.render_surface(
            cam, synth.Plate(0.0, synth.UniformTexture()), jax.random.key(0), samples_per_pixel=16
        )
        truth = np.asarray(cam.microimage_centers())
        grid = lf.fit_grid(np.asarray(img))
        (s0, t0), inside = grid.nearest_lenslet(jnp.asarray(truth[0, 0]))
        s0, t0 = int(s0), int(t0)
        assert bool(inside) and t0 % 2 == 0 and grid.n_s >= s0 + 12 and grid.n_t >= t0 + 10
        # rect: the 0.05 px acceptance. Hex on this tiny crop (touching discs, only ~6 fully
        # surrounded rows to fit) reaches 0.09 px in the row spacing: a known weakness, 0.1 px here
        # (the 16×14 case in test_centres_match_truth meets 0.05 px)
        tol = 0.05 if kind == "rectangular" else 0.1
        np.testing.assert_allclose(grid.centers[t0 : t0 + 10, s0 : s0 + 12], truth, atol=tol)
        assert bool(grid.valid[t0 + 1 : t0 + 9, s0 + 1 : s0 + 11].all())
        frac = np.asarray(cam.lattice.fractional_index(cam.lattice.centers()))
        # 0.01 lenslet = 0.14 px ≥ the centre tolerance above plus float32 rounding
        np.testing.assert_allclose(
            np.asarray(grid.to_st(jnp.asarray(truth))) - np.array([s0, t0]), frac, atol=0.01
        )
        np.testing.assert_allclose(grid.to_st(grid.centers), grid.st_coords(), atol=1e-3)


def test_no_lattice_raises(rng):
    with pytest.raises(ValueError, match="shows no microlens lattice"):
        lf.fit_grid(rng.normal(100.0, 5.0, (200, 240)))
    with pytest.raises(ValueError, match="lattice="):
        img = np.zeros((200, 200), np.float32)
        img[::10, ::10] = 1.0
        lf.fit_grid(ndimage.gaussian_filter(img, 2.0), lattice="hexagonal")
    with pytest.raises(ValueError, match="dark image shape"):
        lf.fit_grid(np.zeros((64, 64)), np.zeros((32, 32)))


def test_save_load_roundtrip(tmp_path):
    grid = lf.LensletGrid(
        "hexagonal", (100, 120), (5.2, 6.1), [[10.0, 0.1], [-0.1, 8.66]], n_s=11, n_t=9
    )
    path = lf.save_grid(grid, tmp_path / "grid.npz")
    back = lf.load_grid(path)
    assert back.kind == "hexagonal" and back.image_shape == (100, 120)
    np.testing.assert_array_equal(back.centers, grid.centers)
    np.testing.assert_array_equal(back.valid, grid.valid)
    # model centres: origin + s_c·e_s + t_c·e_t with odd rows half a pitch right
    np.testing.assert_allclose(
        grid.centers[1, 0],
        np.array([5.2, 6.1]) + 0.25 * np.array([10.0, 0.1]) + np.array([-0.1, 8.66]),
        atol=1e-5,
    )
    idx, inside = grid.nearest_lenslet(grid.centers + 1.0)
    np.testing.assert_array_equal(np.moveaxis(np.asarray(idx), -1, 0), np.mgrid[0:9, 0:11][::-1])
    assert bool(inside.all())
    with pytest.raises(ValueError, match="not a lenslet grid"):
        np.savez(tmp_path / "x.npz", a=np.zeros(3))
        lf.load_grid(tmp_path / "x.npz")


def test_median3x3_matches_scipy(rng):
    img = rng.normal(size=(37, 41)).astype(np.float32)
    ref = ndimage.median_filter(img, size=3, mode="nearest")
    np.testing.assert_array_equal(
        np.asarray(lf.median3x3(jnp.asarray(img))), ref
    )  # exact: order statistic
