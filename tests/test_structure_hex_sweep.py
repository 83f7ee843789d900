"""The first-pass predictor from a sweep of the disparity slope over all views (issue 13, far
plates on hexagonal cameras): on 40-row half-pitch views the outer views of a ±20 mm plate move
7 rows and 12 columns, a quarter of the (32, 64) first-pass window, where a single view's first
pass loses its peak. Views here are one analytic speckle pattern displaced by exactly
m·(u_k, v_k) (no interpolation), so the truth is known to float precision."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _helpers import hex_plate
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax.calib import Calibration, view_grid
from lffsi_jax.calib._pipeline import view_rows
from lffsi_jax.correlate import piv_stack, window_grid
from lffsi_jax.optics import project
from lffsi_jax.structure import split_reference, surface_settings
from lffsi_jax.structure._frames import HEX_ASPECT
from lffsi_jax.structure._sweep import slope_sweep

SHAPE = (40, 112)  # rows (t), cols (s at half pitch): the hex Fig. 4 crop's views
WINDOWS, OVERLAPS = ((32, 64),), ((16, 48),)
UV = view_grid(4.6)[1:]  # the 68 non-reference perspectives of the hex calibration


def _views(m, seed, *, noise=0.02):
    """Reference and K views of Gaussian speckles (σ 2 rows × 4 cols, the 5–9 microlens dots on
    half-pitch views), view k displaced by m·(v_k/aspect, 2·u_k) px; additive noise."""
    rng = np.random.default_rng(seed)
    n = 140
    centres = rng.uniform([-10, -20], [SHAPE[0] + 10, SHAPE[1] + 20], (n, 2))
    amp = rng.uniform(0.5, 1.0, n)
    d = m * np.stack([UV[:, 1] / HEX_ASPECT, 2.0 * UV[:, 0]], -1)  # (K, 2) px
    rr, cc = np.meshgrid(np.arange(SHAPE[0]), np.arange(SHAPE[1]), indexing="ij")

    def img(shift):
        y = rr[..., None] - shift[0] - centres[:, 0]
        x = cc[..., None] - shift[1] - centres[:, 1]
        return np.sum(amp * np.exp(-0.5 * ((y / 2.0) ** 2 + (x / 4.0) ** 2)), -1)

    ref = img(np.zeros(2)) + noise * rng.normal(size=SHAPE)
    views = np.stack([img(s) + noise * rng.normal(size=SHAPE) for s in d])
    return ref.astype(np.float32), views.astype(np.float32), d


@settings(max_examples=4, deadline=None)
@given(m=st.floats(-1.45, 1.45), seed=st.integers(0, 2**31 - 1))
def test_sweep_finds_far_plate_disparities(m, seed):
    ref, views, d = _views(m, seed)
    grid = window_grid(SHAPE, WINDOWS[0], OVERLAPS[0])
    pred = np.asarray(
        slope_sweep(ref, views, UV, grid, aspect=HEX_ASPECT, resample_s=2, weighting="blackman")
    )
    err = np.abs(pred - d[:, None, None, :])
    # measured max: coarse sweep alone (slope steps ≤ ½ px at the outermost view, parabola)
    # 0.05–0.2 px; with the fine stage (window-offset, edge-masked peaks) 0.004–0.03 px
    assert err.max() < 0.1, (m, err.max())


def _far_plate_views(z0=-20.0):
    """Gaussian views of a 0° speckle plate at ``z0`` seen by the exact Phantom-like hexagonal
    camera (11.5 px per lenslet, 40×40 lenslets: the 40 rows of the small hex Fig. 4 crop), 4
    rays per px, Poisson noise at 2000 counts plus 2 counts read noise; the surface stage's
    settings for a calibration of 69 views (|uv| ≤ 4.6 px), which keep its 49 views |uv| ≤ 4 px
    (``default_uv_radius``); those views."""
    cam, grid, views = hex_plate(z0, jax.random.key(3), 4, lenslets=(40, 40), seed=2)
    cal = Calibration(
        grid, None, {"views": view_grid(4.6)}, "", {}, "bilinear", 0.5 * float(grid.pitch_px)
    )
    s = surface_settings(cal, sweep=True)
    idx, found = view_rows(s.uv, view_grid(4.6))
    assert found.all() and len(s.uv) == 49
    return cam, s, views[idx]


def test_far_plate_predictor_hexagonal():
    """A plate at −20 mm (outer views 7 rows, 12 columns): the first pass, from zero or from the
    sweep, against the exact camera's disparity at each window centre."""
    z0 = -20.0
    cam, s, views = _far_plate_views(z0)
    cfg = s.bundle
    assert cfg.sweep
    ref, others = split_reference(views, s.uv)
    b = np.asarray(s.bundle_uv)[others]
    grid = window_grid(views.shape[1:], cfg.windows[0], cfg.overlaps[0])  # (1, 2) windows
    rc = np.asarray(grid.positions(), np.float64).reshape(-1, 2)  # (row, col) view px
    st0 = np.stack([rc[:, 1] / cfg.resample_s, rc[:, 0]], -1)
    # the plate point seen at each window centre: (s, t) of the centre view is affine in (x, y)
    q = lambda x, y: jnp.asarray([x, y, z0], jnp.float32)  # noqa: E731
    base = np.stack(
        [np.asarray(project(cam, q(*xy), jnp.zeros(2))) for xy in ((0, 0), (1, 0), (0, 1))]
    )
    a = np.stack([base[1] - base[0], base[2] - base[0]], 1)
    xy = np.linalg.solve(a, (st0 - base[0]).T).T
    pts = jnp.asarray(np.c_[xy, np.full(len(xy), z0)], jnp.float32)
    st_k = jax.vmap(lambda p: jax.vmap(lambda w: project(cam, p, w))(jnp.asarray(b)))(pts)
    d = np.asarray(st_k) - st0[:, None, :]  # (n, K, 2) (Δs, Δt)
    truth = np.stack([d[..., 1], d[..., 0] * cfg.resample_s], -1)  # (n, K, 2) px (row, col)
    opts = dict(weighting="blackman", subpixel="gauss9", exclusion=cfg.snr_exclusion)
    w, o = cfg.windows[:1], cfg.overlaps[:1]
    k = len(others)
    sweep = slope_sweep(
        views[ref], views[others], b, grid, aspect=cfg.aspect, resample_s=cfg.resample_s
    )
    # The sweep's slope against the truth per window: a disparity scale error, i.e. a depth
    # error (1 % at −20 mm ≈ 1.2 microlenses through the exact DLFC; RESULTS.md, "Hexagonal
    # surfaces, third pass"). Measured on 69 views with the one-sided Gaussian window: the
    # coarse sweep alone (before the fine stage) −1.16 / −3.86 %, median |error| 0.077 px; with
    # it +0.29 / −0.66 %, 0.019 px. The surface stage's 49 views with the symmetric window
    # (RESULTS.md, "Symmetric view footprints"): +0.09 / −2.16 %, median 0.006 px (0.079 in the
    # second window).
    p = np.moveaxis(np.asarray(sweep).reshape(k, -1, 2), 0, 1)
    scale = np.sum(p * truth, (1, 2)) / np.sum(truth * truth, (1, 2)) - 1.0
    print(f"sweep slope error per window {scale}, median |error| {np.median(np.abs(p - truth))}")
    assert np.all(np.abs(scale) < 0.025) and np.abs(scale).min() < 0.005, scale
    assert np.median(np.abs(p - truth)) < 0.04
    lost = {}
    for name, first in (("zero", None), ("sweep", sweep)):
        r = piv_stack(views[ref], views[others], w, o, predictor=first, **opts)
        e = np.abs(np.moveaxis(np.asarray(r.displacement).reshape(k, -1, 2), 0, 1) - truth)
        lost[name] = float(np.mean(np.any(e > 2.0, -1)))
    print(f"−20 mm first-pass vectors > 2 px off: {lost}")
    # measured: zero start 97 % of the window-views, sweep 0 % (56×40 lenslets, 16 rays per px:
    # 64 % / 0 %; the predictor after all three passes 24.8 % / 1.3 %, RESULTS.md)
    assert lost["zero"] > 0.15
    assert lost["sweep"] < 0.05


def test_piv_stack_predictor_shape_is_named():
    ref, views, _ = _views(0.5, 1)
    with pytest.raises(ValueError, match=r"predictor must be \(K, \*first-pass grid, ndim\)"):
        piv_stack(ref, views, WINDOWS, OVERLAPS, predictor=jnp.zeros((68, 2, 2, 2)))
