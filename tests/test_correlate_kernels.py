"""Correlation kernels against analytic results and numpy/scipy references."""

from __future__ import annotations

import itertools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage as ndi

from lffsi_jax.correlate import (
    correlate_windows,
    extract_windows,
    find_peaks,
    interp_matrix,
    normalized_median_test,
    pair_overlap,
    replace_outliers,
    resample,
    warp,
    window_grid,
)
from lffsi_jax.correlate._deform import spline_coefficients
from lffsi_jax.correlate._validate import nanmedian


def _np_corr(a, b, ndim):
    ax = tuple(range(-ndim, 0))
    a0 = a - a.mean(ax, keepdims=True)
    b0 = b - b.mean(ax, keepdims=True)
    c = np.fft.ifftn(np.conj(np.fft.fftn(a0, axes=ax)) * np.fft.fftn(b0, axes=ax), axes=ax).real
    c = np.fft.fftshift(c, axes=ax)
    return c / np.sqrt((a0**2).sum(ax) * (b0**2).sum(ax)).reshape(*a.shape[:-ndim], *[1] * ndim)


# ---------------------------------------------------------------- windows
def test_window_grid_layout():
    g = window_grid((100, 70), 32, 16)
    # (100 - 32) // 16 + 1 = 5 rows, (70 - 32) // 16 + 1 = 3 cols; margins 4 and 3 split evenly
    assert g.counts == (5, 3) and g.step == (16, 16) and g.offset == (2, 3)
    np.testing.assert_array_equal(g.starts(0), [2, 18, 34, 50, 66])
    np.testing.assert_allclose(g.centres(1), [3 + 15.5, 19 + 15.5, 35 + 15.5])
    assert g.positions().shape == (5, 3, 2)


@pytest.mark.parametrize(
    "bad", [dict(window=200), dict(window=16, overlap=16), dict(window=(8, 8, 8))]
)
def test_window_grid_errors(bad):
    with pytest.raises(ValueError):
        window_grid((64, 64), bad["window"], bad.get("overlap", 0))


@pytest.mark.parametrize(
    "shape,window,overlap", [((40, 50), 16, 8), ((20, 24, 28), (8, 8, 12), (4, 0, 6))]
)
def test_extract_windows_matches_slicing(rng, shape, window, overlap):
    img = rng.random(shape).astype(np.float32)
    g = window_grid(shape, window, overlap)
    got = np.asarray(extract_windows(jnp.asarray(img), g))
    assert got.shape == (*g.counts, *g.window)
    for idx in itertools.product(*[range(n) for n in g.counts]):
        sl = tuple(slice(g.starts(k)[i], g.starts(k)[i] + g.window[k]) for k, i in enumerate(idx))
        np.testing.assert_array_equal(got[idx], img[sl])


# ---------------------------------------------------------------- FFT correlation
@pytest.mark.parametrize("window", [(16, 16), (15, 12), (8, 8, 8)])
def test_correlation_matches_numpy(rng, window):
    nd = len(window)
    a = rng.random((5, *window)).astype(np.float32)
    b = rng.random((5, *window)).astype(np.float32)
    got = np.asarray(correlate_windows(jnp.asarray(a), jnp.asarray(b), ndim=nd))
    # float32 FFT round trip of unit-normalised maps: ~1e-6 rounding
    np.testing.assert_allclose(
        got, _np_corr(a.astype(np.float64), b.astype(np.float64), nd), atol=2e-6
    )


@pytest.mark.parametrize("weighting", [None, "blackman"])
def test_exact_match_peaks_at_one(rng, weighting):
    a = rng.random((4, 32, 32)).astype(np.float32)
    c = np.asarray(correlate_windows(jnp.asarray(a), jnp.asarray(a), weighting=weighting))
    # normalised so that identical windows give exactly 1 at the zero-shift index W // 2
    np.testing.assert_allclose(c[:, 16, 16], 1.0, atol=1e-5)
    assert np.all(c.reshape(4, -1).max(-1) <= 1.0 + 1e-5)


def test_reference_vs_stack_broadcasts(rng):
    ref = rng.random((6, 16, 16)).astype(np.float32)
    stack = rng.random((3, 6, 16, 16)).astype(np.float32)
    got = np.asarray(correlate_windows(jnp.asarray(ref), jnp.asarray(stack)))
    loop = np.stack(
        [np.asarray(correlate_windows(jnp.asarray(ref), jnp.asarray(s))) for s in stack]
    )
    np.testing.assert_allclose(got, loop, atol=1e-6)


def test_textureless_windows_give_zero_map():
    a = jnp.ones((2, 16, 16))
    c = correlate_windows(a, a)
    assert np.all(np.asarray(c) == 0.0)
    pk = find_peaks(c)
    assert not np.any(np.asarray(pk.valid)) and np.all(np.isnan(np.asarray(pk.shift)))


# ---------------------------------------------------------------- peaks
def _gauss_map(shape, centre, sigma=1.3, height=1.0):
    grids = np.meshgrid(*[np.arange(n, dtype=np.float64) for n in shape], indexing="ij")
    r2 = sum((g - c) ** 2 for g, c in zip(grids, centre, strict=True))
    return height * np.exp(-r2 / (2 * sigma**2))


@pytest.mark.parametrize("method", ["gauss3", "gauss9"])
def test_subpixel_gaussian_exact_2d(method):
    # A sampled Gaussian peak is a quadric in log space: both fits are exact (float32 rounding).
    true = np.array([[3.3, -2.45], [-0.2, 0.49], [5.0, 1.0]])
    maps = np.stack([_gauss_map((32, 32), 16 + t) for t in true]).astype(np.float32)
    pk = find_peaks(jnp.asarray(maps), subpixel=method)
    np.testing.assert_allclose(np.asarray(pk.shift), true, atol=2e-4)
    assert np.all(np.asarray(pk.valid))
    np.testing.assert_allclose(np.asarray(pk.strength), maps.reshape(3, -1).max(-1))


def test_gauss9_handles_elliptic_rotated_peak():
    # ln c = -(q(x)) with a cross term: 3-point fits are biased, the 9-point fit is exact.
    y, x = np.meshgrid(np.arange(32.0), np.arange(32.0), indexing="ij")
    dy, dx = y - 16.3, x - 15.8
    c = np.exp(-(dy**2 / 2.0 + dx**2 / 4.0 + 0.4 * dx * dy)).astype(np.float32)
    g9 = np.asarray(find_peaks(jnp.asarray(c), subpixel="gauss9").shift)
    g3 = np.asarray(find_peaks(jnp.asarray(c), subpixel="gauss3").shift)
    np.testing.assert_allclose(g9, [0.3, -0.2], atol=2e-4)
    assert np.max(np.abs(g3 - [0.3, -0.2])) > 0.05  # the per-axis fit ignores the cross term


def test_subpixel_3d_and_parabolic():
    true = np.array([1.25, -3.4, 0.3])
    m = _gauss_map((16, 16, 16), 8 + true).astype(np.float32)
    np.testing.assert_allclose(
        np.asarray(find_peaks(jnp.asarray(m), ndim=3).shift), true, atol=2e-4
    )
    # parabolic: exact for a sampled parabola around the peak
    x = np.arange(16.0)
    par = (10.0 - (x[:, None] - 8.3) ** 2 - (x[None, :] - 7.6) ** 2).astype(np.float32)
    sh = np.asarray(find_peaks(jnp.asarray(par), subpixel="parabolic").shift)
    np.testing.assert_allclose(sh, [0.3, -0.4], atol=1e-4)


def test_border_peaks_flagged():
    maps = np.stack(
        [_gauss_map((16, 16), c) for c in [(0.0, 7.0), (8.0, 15.2), (7.0, 7.0)]]
    ).astype(np.float32)
    pk = find_peaks(jnp.asarray(maps))
    np.testing.assert_array_equal(np.asarray(pk.valid), [False, False, True])
    assert np.all(np.isnan(np.asarray(pk.shift)[:2])) and np.all(np.asarray(pk.snr)[:2] == 0)
    # with the overlap correction (which may step the integer peak) a border maximum stays flagged
    from lffsi_jax.correlate import pair_overlap

    pk = find_peaks(jnp.asarray(maps), overlap=pair_overlap((16, 16), None))
    np.testing.assert_array_equal(np.asarray(pk.valid), [False, False, True])
    assert np.all(np.isnan(np.asarray(pk.shift)[:2]))


def test_peak_ratio_snr():
    m = _gauss_map((32, 32), (10, 10), sigma=1.0) + _gauss_map(
        (32, 32), (22, 24), sigma=1.0, height=0.4
    )
    pk = find_peaks(jnp.asarray(m.astype(np.float32)), exclusion=2)
    # highest 1.0 at (10, 10); second highest outside the 5×5 box is the other peak, 0.4
    np.testing.assert_allclose(float(pk.snr), 1.0 / 0.4, rtol=1e-4)


@pytest.mark.parametrize("ndim", [2, 3])
def test_peak_ratio_ignores_the_flank_of_a_broad_peak(ndim):
    """A single peak broader than the exclusion box (a 5–9 px speckle's correlation) has no
    second peak: the ratio is inf, not peak / flank value at the box edge (≈ 1.3 here). Its
    height is the second peak's value where one is added (in 3D too)."""
    shape, centre = (32,) * ndim, (12,) * ndim
    broad = _gauss_map(shape, centre, sigma=4.0)
    pk = find_peaks(
        jnp.asarray(broad.astype(np.float32)), ndim=ndim, subpixel="gauss3", exclusion=2
    )
    assert np.isinf(float(pk.snr)) and bool(pk.valid)
    other = tuple(c + 12 for c in centre)
    two = broad + _gauss_map(shape, other, sigma=1.0, height=0.3)
    pk = find_peaks(jnp.asarray(two.astype(np.float32)), ndim=ndim, subpixel="gauss3", exclusion=2)
    second = two[other]  # the added peak rides on the broad one's tail
    np.testing.assert_allclose(float(pk.snr), two[centre] / second, rtol=1e-4)


# ---------------------------------------------------------------- validation
def _np_median_test(u, eps, thr):
    """Hand-written loop reference of the normalised median test (vector norm of components)."""
    grid = u.shape[:-1]
    out = np.zeros(grid, bool)
    for idx in itertools.product(*[range(n) for n in grid]):
        if not np.all(np.isfinite(u[idx])):
            out[idx] = True
            continue
        nb = []
        for off in itertools.product((-1, 0, 1), repeat=len(grid)):
            j = tuple(i + o for i, o in zip(idx, off, strict=True))
            if any(o != 0 for o in off) and all(0 <= jj < n for jj, n in zip(j, grid, strict=True)):
                if np.all(np.isfinite(u[j])):
                    nb.append(u[j])
        if not nb:
            continue
        nb = np.array(nb)
        med = np.median(nb, 0)
        rm = np.median(np.abs(nb - med), 0)
        out[idx] = np.sqrt(np.sum(((u[idx] - med) / (rm + eps)) ** 2)) > thr
    return out


@pytest.mark.parametrize("grid", [(9, 11), (5, 6, 4)])
def test_median_test_matches_reference(rng, grid):
    nd = len(grid)
    u = (rng.normal(0, 0.15, (*grid, nd)) + 2.0).astype(np.float32)
    flat = u.reshape(-1, nd)
    bad = rng.choice(len(flat), 6, replace=False)
    flat[bad] += rng.choice([-3.0, 3.0], (6, nd))
    flat[bad[0]] = np.nan  # an invalid vector: reported as outlier, ignored as neighbour
    got, _ = normalized_median_test(jnp.asarray(u), eps=0.1, threshold=2.0)
    np.testing.assert_array_equal(np.asarray(got), _np_median_test(u.astype(np.float64), 0.1, 2.0))
    assert np.all(np.asarray(got).reshape(-1)[bad])  # planted 3 px outliers are found


def test_replace_outliers_uses_valid_neighbour_median(rng):
    u = rng.normal(0, 1, (6, 7, 2)).astype(np.float32)
    valid = np.ones((6, 7), bool)
    valid[2, 3] = valid[2, 4] = False
    filled, ok = replace_outliers(jnp.asarray(u), jnp.asarray(valid), n_iter=1)
    nb = [u[i, j] for i in (1, 2, 3) for j in (2, 3, 4) if (i, j) != (2, 3) and valid[i, j]]
    np.testing.assert_allclose(np.asarray(filled)[2, 3], np.median(nb, 0), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(filled)[valid], u[valid])
    assert np.all(np.asarray(ok))
    # nothing valid at all: nothing can be filled, flagged instead of invented
    _, ok0 = replace_outliers(jnp.asarray(u), jnp.zeros((6, 7), bool))
    assert not np.any(np.asarray(ok0))


@pytest.mark.parametrize("m", [3, 8, 26])
def test_nanmedian_network(rng, m):
    x = rng.random((500, m))
    x[rng.random(x.shape) < 0.3] = np.nan
    x[0] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy warns on the all-NaN row
        ref = np.nanmedian(x, -1)
    got = np.asarray(nanmedian(jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(got, ref, atol=1e-6)  # float32 storage of [0, 1) values


# ---------------------------------------------------------------- deformation
@pytest.mark.parametrize("order", [1, 3, 5])
def test_warp_matches_scipy(rng, order):
    img = rng.random((30, 41)).astype(np.float32)
    yy, xx = np.meshgrid(np.arange(30.0), np.arange(41.0), indexing="ij")
    co = np.stack([yy + 0.7 * np.sin(xx / 5), xx - 1.3 * np.cos(yy / 7)])
    got = np.asarray(warp(jnp.asarray(img), jnp.asarray(co, jnp.float32), order))
    mode = "nearest" if order == 1 else "mirror"
    ref = ndi.map_coordinates(
        img.astype(np.float64), np.clip(co, 0, [[[29]], [[40]]]), order=order, mode=mode
    )
    # identical interpolants; differences are float32 rounding of O(1) values
    np.testing.assert_allclose(got, ref, atol=1e-5)
    if order > 1:
        np.testing.assert_allclose(
            np.asarray(spline_coefficients(jnp.asarray(img), order)),
            ndi.spline_filter(img.astype(np.float64), order, mode="mirror"),
            atol=1e-5,
        )


def test_interp_matrix_reproduces_linear_and_clamps():
    """Linear fields are reproduced inside and up to one grid spacing beyond the ends (the
    pixels between the outermost window centres and the image border), constant further out."""
    src = np.array([7.5, 23.5, 39.5, 55.5])
    dst = np.array([0.0, 10.0, 31.0, 55.5, 70.0, 71.5, 90.0])
    for order in (1, 3):
        m = interp_matrix(src, dst, order)
        np.testing.assert_allclose(
            m @ (2 * src + 1), [1.0, 21.0, 63.0, 112.0, 141.0, 144.0, 144.0], atol=1e-4
        )
        np.testing.assert_allclose(m.sum(1), 1.0, atol=1e-6)
        m0 = interp_matrix(src, dst, order, extend=0.0)
        np.testing.assert_allclose(
            m0 @ (2 * src + 1), [16.0, 21.0, 63.0, 112.0, 112.0, 112.0, 112.0], atol=1e-4
        )
    field = jnp.asarray(np.random.default_rng(0).random((4, 5, 2)), jnp.float32)
    mats = [interp_matrix(src, dst, 3), interp_matrix(np.arange(5.0), np.arange(5.0), 3)]
    out = np.asarray(resample(field, mats))
    np.testing.assert_allclose(out, np.einsum("ai,ijc->ajc", mats[0], np.asarray(field)), rtol=1e-5)


def test_predictor_smoother_keeps_linear_fields():
    """The [1, 2, 1] predictor smoother leaves linear fields unchanged, end nodes included (a
    repeated edge value would pull each end node a quarter grid step of gradient inwards)."""
    from lffsi_jax.correlate._multipass import _smoother

    for n in (3, 5, 9):
        lin = 3.0 * np.arange(n) - 2.0
        np.testing.assert_allclose(_smoother(n, True) @ lin, lin, atol=1e-5)
        noise = (-1.0) ** np.arange(n)  # grid-scale noise is damped inside
        assert np.all(np.abs((_smoother(n, True) @ noise)[1:-1]) < 1e-6)


def test_warp_is_jittable_and_exact_at_integers(rng):
    img = jnp.asarray(rng.random((20, 20)).astype(np.float32))
    yy, xx = jnp.meshgrid(jnp.arange(20.0), jnp.arange(20.0), indexing="ij")
    for order in (1, 3, 5):
        out = jax.jit(warp, static_argnums=2)(img, jnp.stack([yy, xx]), order)
        np.testing.assert_allclose(np.asarray(out), np.asarray(img), atol=2e-6)


# ---------------------------------------------------------------- window-overlap bias
@pytest.mark.parametrize("weighting", [None, "blackman"])
def test_pair_overlap_matches_brute_force(weighting):
    from lffsi_jax.correlate import pair_overlap, window_weights

    window = (8, 12)
    w = window_weights(window, weighting)
    w = np.ones(window) if w is None else w.astype(np.float64)
    got = pair_overlap(window, weighting)
    ref = np.zeros(window)
    for i, j in itertools.product(range(window[0]), range(window[1])):
        sy, sx = i - window[0] // 2, j - window[1] // 2
        a = w[max(0, -sy) : window[0] - max(0, sy), max(0, -sx) : window[1] - max(0, sx)]
        b = w[max(0, sy) : window[0] + min(0, sy), max(0, sx) : window[1] + min(0, sx)]
        ref[i, j] = (a * b).sum() / (w * w).sum()
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-7)  # float32 of an exact sum


@pytest.mark.parametrize("weighting", [None, "blackman"])
def test_unbias_removes_pull_towards_zero(weighting):
    """Single pass, broad particle images (d = 6 px) in 16-px windows: the window edge (and the
    taper) pull the peak towards zero by 0.3–0.5 px; dividing the pair overlap out of the fit
    must remove most of it. ~900 windows, per-window std ≈ 0.2 px → standard error ≈ 0.01 px."""
    from lffsi_jax.correlate import piv2d
    from lffsi_jax.correlate._testing import particle_pair

    true = np.array([2.3, -1.7])
    a, b = particle_pair((256, 256), true, np.random.default_rng(0), diameter=6.0, density=0.02)
    bias = {}
    for ub in (False, True):
        r = piv2d(jnp.asarray(a), jnp.asarray(b), (16,), (8,), weighting=weighting, unbias=ub)
        d = np.asarray(r.displacement)[2:-2, 2:-2].reshape(-1, 2)
        bias[ub] = np.abs(d.mean(0) - true)
    assert np.all(bias[False] > 0.2), bias
    assert np.all(bias[True] < 0.08), bias
    assert np.all(bias[True] < 0.25 * bias[False]), bias


# ---------------------------------------------------------------- fast paths (same results)
def test_tied_maxima_take_the_first_in_c_order(rng):
    # two equal maxima: the peak is the first in C (row-major) order, as np.argmax, also in 3D
    for shape, p1, p2 in [((16, 16), (5, 11), (9, 3)), ((8, 8, 8), (2, 5, 6), (5, 2, 1))]:
        m = (0.05 * rng.random(shape)).astype(np.float32)
        m[p1] = m[p2] = 1.0
        pk = find_peaks(jnp.asarray(m), ndim=len(shape))
        centre = np.array(shape) // 2
        # neighbours are < 0.05 of the peak: the subpixel offset is far below 0.5 px
        np.testing.assert_allclose(np.asarray(pk.shift), np.array(p1) - centre, atol=0.3)


@pytest.mark.parametrize(("weighting", "subpixel"), [(None, "gauss3"), ("blackman", "gauss9")])
def test_chunked_grid_matches_whole_grid(rng, monkeypatch, weighting, subpixel):
    from lffsi_jax.correlate import _gridcorr

    # small chunks (3 windows of 16², 13 × 10 = 130 windows):
    # many chunks and an overlapping last one
    monkeypatch.setattr(_gridcorr, "_CHUNK", 3 * 16 * 16)
    a = rng.random((110, 90)).astype(np.float32)
    b = np.roll(a, (2, -1), (0, 1)) + 0.2 * rng.random((110, 90)).astype(np.float32)
    g = window_grid(a.shape, 16, 8)
    ov = pair_overlap(g.window, weighting)
    ref = find_peaks(
        correlate_windows(
            extract_windows(jnp.asarray(a), g),
            extract_windows(jnp.asarray(b), g),
            weighting=weighting,
        ),
        subpixel=subpixel,
        overlap=ov,
    )
    got = _gridcorr.grid_peaks(
        jnp.asarray(a),
        jnp.asarray(b),
        g,
        weighting=weighting,
        subpixel=subpixel,
        exclusion=2,
        overlap=ov,
    )
    np.testing.assert_array_equal(np.asarray(got.valid), np.asarray(ref.valid))
    # same maps up to float32 rounding (normalisation applied to the peak values only)
    for f in ("shift", "snr", "strength"):
        np.testing.assert_allclose(
            np.asarray(getattr(got, f)), np.asarray(getattr(ref, f)), rtol=1e-4, atol=1e-5
        )


def test_deform_pair_matches_warp_formula(rng):
    from lffsi_jax.correlate import deform_pair

    a, b = (rng.random((40, 52)).astype(np.float32) for _ in range(2))
    yy, xx = np.meshgrid(np.arange(40.0), np.arange(52.0), indexing="ij")
    d = np.stack([1.3 * np.sin(xx / 9), -2.1 * np.cos(yy / 6)], -1).astype(np.float32)
    grid = np.stack([yy, xx]).astype(np.float32)
    dd = np.moveaxis(d, -1, 0)
    for order in (1, 3, 5):
        da, db = deform_pair(jnp.asarray(a), jnp.asarray(b), jnp.asarray(d), order=order)
        # independent reference: SciPy map_coordinates at the clamped displaced positions
        mode = "nearest" if order == 1 else "mirror"
        hi = np.array([39.0, 51.0])[:, None, None]
        ra = ndi.map_coordinates(
            a.astype(np.float64), np.clip(grid - 0.5 * dd, 0, hi), order=order, mode=mode
        )
        rb = ndi.map_coordinates(
            b.astype(np.float64), np.clip(grid + 0.5 * dd, 0, hi), order=order, mode=mode
        )
        np.testing.assert_allclose(np.asarray(da), ra, atol=1e-5)  # float32 rounding of O(1) values
        np.testing.assert_allclose(np.asarray(db), rb, atol=1e-5)
        _, db1 = deform_pair(
            jnp.asarray(a), jnp.asarray(b), jnp.asarray(d), order=order, symmetric=False
        )
        rb1 = ndi.map_coordinates(
            b.astype(np.float64), np.clip(grid + dd, 0, hi), order=order, mode=mode
        )
        np.testing.assert_allclose(np.asarray(db1), rb1, atol=1e-5)
