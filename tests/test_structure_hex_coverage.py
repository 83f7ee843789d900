"""View pixels off the sensor (issue 13, RESULTS.md "Hexagonal 0° plates"): on a hexagonal grid
the last lenslet of every other row hangs off the sensor, and the half-pitch resampling mixes its
dark samples into the border view columns, the same in every view. Those columns pulled the
border windows towards zero disparity (0° plate at −8 mm: +0.3 … +0.7 microlenses in the last
window column). ``surface_settings`` now finds the covered view pixels (``view_box``) and the
final pass leaves the rest out (``measure_disparities(box=)``)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_structure_hex_windows import _calibration, _camera, _model_grid

from lffsi_jax.calib import Calibration, view_grid
from lffsi_jax.lightfield import LensletGrid, row_shift
from lffsi_jax.structure import measure_disparities, surface_settings
from lffsi_jax.structure._coverage import COVERED, hold_box, view_box

SHAPE = (40, 112)  # half-pitch hexagonal views (rows, cols), as the Fig. 4 crop
# the coverage of the border view columns of the matrix's hexagonal crop (views of an all-ones
# image, min over 81 views): 0.215 / 0.411 / 0.804 from the left, 0.804 / 0.411 / 0.215 / 0
# from the right
EDGE = np.ones(SHAPE[1], np.float32)
EDGE[:3] = [0.215, 0.411, 0.804]
EDGE[-4:] = [0.804, 0.411, 0.215, 0.0]
BOX = ((0, SHAPE[0]), (3, SHAPE[1] - 4))


def _coverage_reference(cam, grid, uv):
    """Min over the views of each view pixel's share on the sensor, NumPy: bilinear samples of
    an all-ones image that is 0 beyond the sensor (a sample x px past the edge keeps 1 − x),
    then the rows' linear interpolation at s = j/2 − shift(t)."""
    c = np.asarray(grid.centers, np.float64)  # (n_t, n_s, 2) px (x, y)
    h, w = grid.image_shape
    p = c[None] + np.asarray(uv, np.float64)[:, None, None]
    out = np.maximum(np.maximum(-p, p - np.array([w - 1.0, h - 1.0])), 0.0)
    cov = np.prod(np.clip(1.0 - out, 0.0, 1.0), -1)  # (K, n_t, n_s)
    n_t, n_s = cov.shape[1:]
    t = np.arange(n_t)
    q = np.clip(
        np.arange(2 * n_s)[None] / 2.0 - np.asarray(row_shift("hexagonal", t))[:, None], 0, n_s - 1
    )
    q0 = np.clip(np.floor(q), 0, n_s - 2).astype(int)
    f = q - q0
    rows = t[:, None]
    return ((1 - f) * cov[:, rows, q0] + f * cov[:, rows, q0 + 1]).min(0)


def _wide_calibration(cam, radius):
    """A calibration whose grid has one more lenslet column on either side, beyond the sensor's
    edge, as ``fit_grid`` finds them (the matrix's 56-lenslet hexagonal crop: 58 columns, the
    outer ones' microimages wholly or partly off the sensor)."""
    g = _model_grid(cam)
    c = np.asarray(g.centers, np.float64)
    e_s = c[0, 1] - c[0, 0]
    wide = np.concatenate([c[:, :1] - e_s, c, c[:, -1:] + e_s], 1)
    grid = LensletGrid(g.kind, g.image_shape, np.asarray(g.origin) - e_s, g.basis, wide)
    return Calibration(grid, None, {"views": view_grid(radius)}, "", {}, "bilinear", 5.75)


def test_view_box_is_the_covered_part():
    cam = _camera()  # Phantom-like, 11.5 px per lenslet, 32 × 48 lenslets
    cal = _wide_calibration(cam, 4.6)
    uv = view_grid(4.6)
    box = view_box(cal.grid, uv, "bilinear", 2)
    good = _coverage_reference(cam, cal.grid, uv) >= COVERED
    assert box is not None
    (r0, r1), (c0, c1) = box
    print(f"box rows {r0}:{r1} of {good.shape[0]}, cols {c0}:{c1} of {good.shape[1]}")
    assert good[r0:r1, c0:c1].all()  # every pixel of the box is covered
    # and it is as large as the coverage allows: each line just outside it holds an uncovered
    # pixel (of the box's span)
    for line in (
        good[r0 - 1, c0:c1] if r0 else None,
        good[r1, c0:c1] if r1 < good.shape[0] else None,
        good[r0:r1, c0 - 1] if c0 else None,
        good[r0:r1, c1] if c1 < good.shape[1] else None,
    ):
        assert line is None or not line.all()
    assert c1 - c0 >= good.shape[1] - 8  # only the border columns go (≤ 2 lenslets a side)
    # the default road: surface_settings carries the box of the calibration's own kernel
    assert surface_settings(cal, uv_radius=4.6, view_kernel="bilinear").bundle.view_box == box
    # grids whose footprints all lie inside the sensor: no box (the rectangular crops and the
    # model grids: unchanged)
    for inside in (_calibration(_camera("rectangular"), 4.6), _calibration(cam, 4.6)):
        assert surface_settings(inside, uv_radius=4.6).bundle.view_box is None


@settings(max_examples=20, deadline=None)
@given(r0=st.integers(0, 5), c0=st.integers(0, 9), dr=st.integers(1, 6), dc=st.integers(1, 9))
def test_hold_box_is_the_nearest_inside_pixel(r0, c0, dr, dc):
    v = np.random.default_rng(r0 + 10 * c0).normal(size=(2, 12, 20)).astype(np.float32)
    box = ((r0, r0 + dr), (c0, c0 + dc))
    out = np.asarray(hold_box(v, box))
    assert np.array_equal(out[:, r0 : r0 + dr, c0 : c0 + dc], v[:, r0 : r0 + dr, c0 : c0 + dc])
    i = np.clip(np.arange(12), r0, r0 + dr - 1)
    j = np.clip(np.arange(20), c0, c0 + dc - 1)
    assert np.array_equal(out, v[:, i][:, :, j])


def _plate_views(seed=0):
    """Reference and 12 views of a 0° plate, view_k(x + d_k) = ref(x), d_k ∝ (v, u) of the
    view (up to 2 rows and 4.5 columns), each times the same border-column coverage ``EDGE``."""
    rng = np.random.default_rng(seed)
    c = rng.uniform([-4.0, -8.0], [SHAPE[0] + 4.0, SHAPE[1] + 8.0], (180, 2))
    s, a = rng.uniform(1.5, 3.0, 180), rng.uniform(0.5, 1.0, 180)
    r, q = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]].astype(np.float64)

    def f(dr, dc):
        d2 = (r[..., None] - dr - c[:, 0]) ** 2 + (q[..., None] - dc - c[:, 1]) ** 2
        return np.sum(a * np.exp(-d2 / (2.0 * s**2)), -1) * EDGE

    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    d = np.stack([2.0 * np.sin(ang), 4.5 * np.cos(ang)], -1)  # (row, col) px
    views = np.stack([f(*dk) for dk in d]).astype(np.float32)
    return f(0.0, 0.0).astype(np.float32), views, d


@pytest.mark.parametrize("box", [None, BOX], ids=["old", "box"])
def test_border_windows_keep_their_disparity_scale(box):
    ref, views, d = _plate_views()
    dis = measure_disparities(
        ref,
        views,
        windows=((16, 32), (16, 32)),
        overlaps=((8, 24), (8, 24)),
        resample_s=2,
        predictor="affine",
        box=box,
    )
    true = np.stack([d[:, 1] / 2.0, d[:, 0]], -1)  # (Δs, Δt) lenslets per view
    got = np.asarray(dis.disparity, np.float64)  # (n, K, 2)
    ok = np.asarray(dis.valid) & np.all(np.isfinite(got), -1)
    # per window: the scale of its disparities against the truth − 1 (a depth error)
    scale = np.array(
        [
            np.sum(np.where(o[:, None], g * true, 0)) / np.sum(true[o] ** 2) - 1
            for g, o in zip(got, ok, strict=True)
        ]
    ).reshape(dis.counts)
    border = np.abs(scale[:, [0, -1]])
    inner = np.abs(scale[:, 2:-2])
    print(
        f"{'old' if box is None else 'box'}: border |scale error| max {border.max():.4f}, "
        f"inner max {inner.max():.4f}"
    )
    # measured: inner windows max 0.0033 either way; border windows 0.0225 old, 0.0013 box
    # (0.02 of the disparity at −8 mm is ≈ 0.4 microlenses of depth, the matrix's excess)
    assert inner.max() < 0.008  # away from the border both are the texture's own match
    if box is None:  # the dark border columns pull the border windows towards zero
        assert border.max() > 0.012
    else:
        assert border.max() < 0.005
