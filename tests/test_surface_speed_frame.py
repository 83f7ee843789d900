"""One surface frame through ``structure.reconstruct_frame`` with the matrix-product Gaussian
decode against the gather kernel it replaced: the same point cloud on a rendered speckle plate
(a small rectangular crop), and the same cloud whether the frame comes as uint16 counts, as
float32, on the host or on the device."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from lffsi_jax.calib import Calibration, fit_dlfc, view_grid
from lffsi_jax.lightfield import LensletGrid, _decode
from lffsi_jax.optics import crop, imperx_b6620, project, render_surface
from lffsi_jax.structure import reconstruct_frame, surface_settings
from lffsi_jax.synth import Plate, SpeckleTexture

Z_MM = 8.0


@functools.cache
def _case():
    """(calibration, settings, uint16 frame) of a 10°-tilted speckle plate at 8 mm."""
    cam = crop(imperx_b6620("rectangular"), 36, 28)
    uv = view_grid(2.0)
    half = 0.45 * float(cam.object_pitch) * np.array([36, 28])
    g = np.stack(
        np.meshgrid(*(np.linspace(-h, h, 5) for h in half), np.linspace(-12, 12, 7), indexing="ij"),
        -1,
    ).reshape(-1, 3)
    xyz, uvs = np.repeat(g, len(uv), 0), np.tile(uv, (len(g), 1))
    st = jax.vmap(lambda p, q: project(cam, p, q))(
        jnp.asarray(xyz, jnp.float32), jnp.asarray(uvs, jnp.float32)
    )
    dlfc, _ = fit_dlfc(xyz, uvs, np.asarray(st), order=3, z_order=5)
    with jax.numpy_rank_promotion("allow"):
        centres = np.asarray(cam.microimage_centers())
    pitch = float(cam.pixels_per_lenslet)
    grid = LensletGrid(
        "rectangular", (cam.height_px, cam.width_px), centres[0, 0], np.eye(2) * pitch, centres
    )
    cal = Calibration(grid, dlfc, {"views": uv}, "", {})
    ml = float(cam.object_pitch)
    plate = Plate(Z_MM, SpeckleTexture(5 * ml, 9 * ml, seed=3), tilt_deg=10.0)
    img = 2000.0 * render_surface(cam, plate, jax.random.key(1), samples_per_pixel=4)
    return cal, surface_settings(cal), np.asarray(np.rint(img) + 10, np.uint16)


def _cloud(frame, monkeypatch=None):
    cal, settings, _ = _case()
    if monkeypatch is not None:  # the gather kernel: no static patch reach
        monkeypatch.setattr(_decode, "_reach", lambda *_: None)
    pc = reconstruct_frame(frame, cal, settings, jax.random.key(0))
    return np.asarray(pc.xyz), np.asarray(pc.valid)


def test_frame_cloud_equals_gather_decode(monkeypatch):
    """Same valid points, positions within float32 noise: the views differ by summation order
    (≤ 2e-6 of the frame's maximum), which moves a disparity by ~1e-5 px, but a view whose
    disparity sits at the RANSAC inlier threshold can flip in or out of a bundle: median |Δ|
    ≤ 1e-3 mm, max ≤ 0.03 mm (measured: 0.011 mm, 2 of 48 points above 1e-3 mm). And a real
    surface (not an empty or flat-at-zero cloud)."""
    frame = _case()[2]
    xyz, valid = _cloud(frame)
    ref, ref_valid = _cloud(frame, monkeypatch)
    assert valid.sum() >= 0.3 * valid.size
    np.testing.assert_array_equal(valid, ref_valid)
    diff = np.abs(xyz[valid] - ref[valid])
    assert np.median(diff) <= 1e-3 and diff.max() <= 0.03
    assert abs(np.median(xyz[valid, 2]) - Z_MM) < 1.0
    assert np.ptp(xyz[valid, 2]) > 0.5  # the 10° tilt over the field


def test_frame_cloud_same_for_dtype_and_device():
    """uint16 counts, their float32 copy and a device array give bit-identical clouds."""
    frame = _case()[2]
    xyz, valid = _cloud(frame)
    for other in (frame.astype(np.float32), jnp.asarray(frame)):
        x2, v2 = _cloud(other)
        np.testing.assert_array_equal(v2, valid)
        np.testing.assert_array_equal(x2, xyz)
