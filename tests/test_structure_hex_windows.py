"""Correlation windows on half-pitch hexagonal views (issue 13): ``surface_settings`` gives
w rows × 2w columns, the lenslets of the rectangular camera's w-px window (a square w-px window
on half-pitch views spans w/2 lenslets along s and √3/2·w along t, 0.43× as many). Pinned on the
per-view disparity error of a speckle plate seen by a Phantom-like hexagonal camera with 11.5 px
per lenslet, against the exact camera's disparity of each window's plate point."""

from __future__ import annotations

import _helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lffsi_jax.calib import Calibration, view_grid
from lffsi_jax.lightfield import LensletGrid
from lffsi_jax.optics import crop, imperx_b6620, phantom_veo4k, project
from lffsi_jax.structure import measure_disparities, split_reference, surface_settings
from lffsi_jax.structure._frames import _windows

Z0 = 10.0  # mm


def _camera(kind="hexagonal", n_s=32, n_t=48):
    if kind == "rectangular":
        return crop(imperx_b6620("rectangular"), n_s, n_t)
    cam = phantom_veo4k(-0.5)
    pp = cam.lattice.pitch * cam.microimage_scale * cam.relay / 11.5
    return crop(cam.replace(pixel_pitch=pp), n_s, n_t)


def _model_grid(cam) -> LensletGrid:
    c = np.asarray(cam.microimage_centers(), np.float64)
    e_s = c[0, 1] - c[0, 0]
    hexagonal = cam.lattice.kind == "hexagonal"
    e_t = c[1, 0] - c[0, 0] - (0.5 * e_s if hexagonal else 0.0)
    origin = c[0, 0] + (0.25 * e_s if hexagonal else 0.0)
    return LensletGrid(
        cam.lattice.kind, (cam.height_px, cam.width_px), origin, np.stack([e_s, e_t]), c
    )


def _calibration(cam, radius):
    """A calibration of ``cam`` without DLFC (the truth comes from ``project``); the lit disk
    of these f-number-matched cameras is half the microimage pitch (``aperture_radius`` of a
    white measures 5.75 px on the hexagonal one, tests/test_lightfield_footprint.py)."""
    grid = _model_grid(cam)
    r = 0.5 * float(grid.pitch_px)
    return Calibration(grid, None, {"views": view_grid(radius)}, "", {}, "bilinear", r)


@pytest.mark.parametrize("kind", ["rectangular", "hexagonal"])
def test_default_windows_span_the_same_lenslets(kind):
    cam = _camera(kind)
    s = surface_settings(_calibration(cam, 4.6), uv_radius=4.6)
    if kind == "rectangular":  # unchanged: square ints, half overlaps, exclusion 4
        assert s.bundle.windows == (32, 16, 16) and s.bundle.overlaps == (16, 8, 8)
    else:
        assert s.bundle.windows == ((32, 64), (16, 32), (16, 32))
        assert s.bundle.overlaps == ((16, 48), (8, 24), (8, 24))  # w/2 px steps
    assert s.bundle.snr_exclusion == 4
    # halved until they fit; given windows are kept as given; too large ones are named
    assert _windows((20, 80), resample_s=2)[0] == ((16, 32), (8, 16), (8, 16))
    assert _windows((40, 112), (32, 16), None, 2) == ((32, 16), (16, 8))
    with pytest.raises(ValueError, match="do not fit the 60×40"):
        _windows((40, 60), ((32, 64),), ((16, 32),), 2)
    with pytest.raises(ValueError, match="int or \\(rows, cols\\)"):
        _windows((40, 60), ((8, 8, 8),), (4,), 2)


@pytest.fixture(scope="module")
def hex_plate():
    """Gaussian views (69, |uv| ≤ 4.6 px) of a speckle plate at +10 mm, 8 rays per px, Poisson
    noise at 2000 counts plus 2 counts read noise; the calibration; the camera."""
    cam, _, views = _helpers.hex_plate(Z0, jax.random.key(60), 8)
    return cam, _calibration(cam, 4.6), views, 4.6


def _per_view_error(cam, cal, views, radius, **windows):
    """Median |measured − true| per-view disparity (s, t·√3/2), lenslets, over the windows and
    views passing the SNR filter; the true disparity is the exact camera's for the plate point
    seen at each window's location, from where each view looks (``bundle_uv``)."""
    s = surface_settings(cal, uv_radius=radius, **windows)
    cfg = s.bundle
    ref, others = split_reference(views, s.uv)
    dis = measure_disparities(
        views[ref],
        views[others],
        windows=cfg.windows,
        overlaps=cfg.overlaps,
        resample_s=cfg.resample_s,
        snr_exclusion=cfg.snr_exclusion,
    )
    # the plate point of each window: (s, t) of the centre view is affine in (x, y) at z = Z0
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    p = lambda q: jnp.asarray([q[0], q[1], Z0], jnp.float32)  # noqa: E731
    st = np.stack([np.asarray(project(cam, p(q), jnp.zeros(2))) for q in xy])
    a = np.stack([st[1] - st[0], st[2] - st[0]], 1)  # d(s, t)/d(x, y)
    xyw = np.linalg.solve(a, (np.asarray(dis.st) - st[0]).T).T
    b = jnp.asarray(np.asarray(s.bundle_uv)[others])
    pts = jnp.asarray(np.c_[xyw, np.full(len(xyw), Z0)], jnp.float32)
    st_k = jax.vmap(lambda q: jax.vmap(lambda w: project(cam, q, w))(b))(pts)
    st_0 = jax.vmap(lambda q: project(cam, q, jnp.zeros(2)))(pts)
    err = (np.asarray(dis.disparity) - np.asarray(st_k - st_0[:, None])) * [1.0, float(cfg.aspect)]
    good = np.asarray(dis.valid) & (np.asarray(dis.snr) >= float(cfg.snr_threshold))
    good &= np.all(np.isfinite(err), -1)
    return float(np.median(np.abs(err[good]))), int(good.sum())


def test_hex_windows_per_view_disparity_error(hex_plate):
    cam, cal, views, radius = hex_plate
    err, n = _per_view_error(cam, cal, views, radius)
    print(f"hex w × 2w windows: median per-view |error| {err:.4f} lenslets over {n} disparities")
    assert n > 1000  # the windows do measure (of 25 windows × 68 views)
    # measured (lenslets): w × 2w 0.0372 over 1608; the old square (32, 16, 16) windows 0.0622
    # over 1926. Bar 26 % above the new, 24 % below the old (true disparities: up to ~2.8)
    assert err < 0.047
