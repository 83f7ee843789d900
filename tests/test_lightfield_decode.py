"""Decoding: perspective views vs the ray model (optics.project), vs a SciPy reference, exact
recovery of a synthesised light field, and the real plenoptomos data."""

from __future__ import annotations

import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _helpers import Blob
from hypothesis import given
from hypothesis import strategies as st

from lffsi_jax import lightfield as lf
from lffsi_jax import optics, synth


@pytest.mark.parametrize("kind", ["rectangular", "hexagonal"])
def test_view_positions_match_project(kind):
    """A spot's centroid in each perspective view lies where optics.project puts it (< 0.05
    lenslet); for the hexagonal lattice this checks the resampled (s, t) convention."""
    cam = optics.crop(optics.imperx_b6620(kind), 14, 14)
    point = jnp.array([0.07, -0.04, 6.0])
    white = optics.render_surface(
        cam, synth.Plate(0.0, synth.UniformTexture()), jax.random.key(0), samples_per_pixel=4
    )
    raw = optics.render_surface(
        cam,
        synth.Plate(point[2], Blob(point[:2], 1.2 * float(cam.object_pitch))),
        jax.random.key(1),
        samples_per_pixel=16,
    )  # 4 spp leaves ~0.07 lenslet of render noise
    grid = lf.fit_grid(np.asarray(white))
    uv = jnp.array([[0.0, 0.0], [3.0, 0.0], [0.0, -3.0], [-3.0, 3.0], [2.5, 1.5]])
    views, stc = lf.perspective_views(raw, grid, uv)
    assert views.shape == (5, grid.n_t, (2 if kind == "hexagonal" else 1) * grid.n_s)
    w = np.asarray(views)
    cen = (
        np.einsum("ktsc,kts->kc", np.broadcast_to(np.asarray(stc), (5, *stc.shape)), w)
        / w.sum((1, 2))[:, None]
    )
    (s0, t0), _ = grid.nearest_lenslet(
        cam.microimage_centers()[0, 0]
    )  # grid index of camera lenslet (0, 0)
    truth = np.stack([np.asarray(optics.project(cam, point, q)) for q in uv]) + np.array(
        [int(s0), int(t0)]
    )
    # the spot moves by ~1 lenslet between these views; 0.05 lenslet is the acceptance bound
    # (measured ≈ 0.01: render noise and the grid's < 0.05 px error)
    np.testing.assert_allclose(cen, truth, atol=0.05)


@given(seed=st.integers(0, 2**16), ox=st.sampled_from([4, 5]), oy=st.sampled_from([4, 6]))
def test_decode_recovers_synthesised_light_field(seed, ox, oy):
    """A raw image written from a known L[s, t, u, v] on integer centres decodes back exactly."""
    rng = np.random.default_rng(seed)
    n_s, n_t, p, n = 7, 5, 9, 9
    lf_true = rng.uniform(0, 1, (n, n, n_t, n_s)).astype(np.float32)  # [v, u, t, s]
    raw = np.zeros((oy + n_t * p + 4, ox + n_s * p + 4), np.float32)
    for t in range(n_t):
        for s in range(n_s):
            cx, cy = ox + s * p, oy + t * p
            raw[cy - 4 : cy + 5, cx - 4 : cx + 5] = lf_true[:, :, t, s]
    grid = lf.LensletGrid(
        "rectangular", raw.shape, (ox, oy), [[p, 0.0], [0.0, p]], n_s=n_s, n_t=n_t
    )
    out = lf.decode(raw, grid, n_uv=n)
    np.testing.assert_allclose(out.data, lf_true, atol=1e-6)  # exact samples: only float rounding
    np.testing.assert_array_equal(out.u, np.arange(-4, 5))
    np.testing.assert_allclose(out.view(4, 4), lf_true[4, 4])


def test_subpixel_views_match_scipy(rng):
    """Sub-pixel views agree with scipy.ndimage.map_coordinates (order 1) per view."""
    raw = rng.uniform(0, 100, (90, 110)).astype(np.float32)
    grid = lf.LensletGrid(
        "hexagonal", raw.shape, (6.3, 5.7), [[10.1, 0.2], [-0.2, 8.7]], n_s=9, n_t=9
    )
    uv = rng.uniform(-4, 4, (6, 2)).astype(np.float32)
    views, _ = lf.perspective_views(raw, grid, uv, resample=1)
    native = lf.views_numpy_reference(raw, np.asarray(grid.centers), uv)
    # resample=1 on a hex grid interpolates rows at s_c = j: compare the native samples instead
    ref_views, _ = lf.resample_rows(jnp.asarray(native), "hexagonal", 1)
    np.testing.assert_allclose(views, ref_views, rtol=1e-5, atol=1e-3)  # float32 bilinear weights
    dec = lf.decode(raw, grid, n_uv=3, uv_step=0.5)
    ref = lf.views_numpy_reference(raw, np.asarray(grid.centers), np.asarray(dec.uv))
    np.testing.assert_allclose(dec.views(), ref, rtol=1e-5, atol=1e-3)


# edge views on the ramp 3x + 2y (|∇| 3.6 per px): symmetric window measured max 0.24, median
# 0.037 (0.066 / 0.010 px); the one-sided taper it replaced 1.12 / 0.43 (0.31 / 0.12 px)
EDGE_RAMP_TOL = (0.35, 0.1)  # max, median


def _gaussian_views_loop(raw, centers, uv, sigma=0.7, half=3, cut=np.inf):
    """Independent reference: an explicit loop over views, lenslets and the 7×7 taps (float64),
    each tap's weight times a ramp of r, the larger of its pixel centre's distance from the
    lenslet centre and its mirror image's (about the sample position): 1 up to ``cut`` − 1 px, 0
    from ``cut`` + ½ px on."""
    out = np.zeros((len(uv), *centers.shape[:2]))
    h, w = raw.shape
    for k, (u, v) in enumerate(uv):
        for t in range(centers.shape[0]):
            for s_ in range(centers.shape[1]):
                x, y = centers[t, s_, 0] + u, centers[t, s_, 1] + v
                x0, y0 = int(np.round(x)), int(np.round(y))
                num = den = 0.0
                for j in range(y0 - half, y0 + half + 1):
                    for i in range(x0 - half, x0 + half + 1):
                        r = np.hypot(i - centers[t, s_, 0], j - centers[t, s_, 1])
                        r = max(
                            r,
                            np.hypot(2 * x - i - centers[t, s_, 0], 2 * y - j - centers[t, s_, 1]),
                        )
                        ramp = min(max((cut + 0.5 - r) / 1.5, 0.0), 1.0)
                        wgt = ramp * np.exp(-0.5 * ((i - x) ** 2 + (j - y) ** 2) / sigma**2)
                        num += wgt * (raw[j, i] if 0 <= j < h and 0 <= i < w else 0.0)
                        den += wgt
                out[k, t, s_] = num / den if den > 0 else 0.0  # sample beyond the disk: none
    return out


def test_gaussian_views_match_loop_and_are_unbiased(rng):
    """``kernel="gaussian"``: the normalised σ 0.7 px Gaussian of the 7×7 pixels around centre +
    (u, v), its window tapered over the last 1.5 px before half the pitch from the lenslet
    centre and symmetric about the sample (none from the neighbour), against an explicit loop;
    on a linear ramp it returns the ramp at the sample position, near the centre (truncation
    bias < 0.002 px here, the point of the kernel: bilinear weights change their footprint with
    the fractional position, the Gaussian does not) and at the microimage's edge (the window is
    symmetric; the one-sided taper it replaced read 0.12 px inside there, median)."""
    raw = rng.uniform(0, 100, (90, 110)).astype(np.float32)
    grid = lf.LensletGrid(
        "rectangular", raw.shape, (6.3, 5.7), [[10.1, 0.2], [-0.2, 8.7]], n_s=9, n_t=9
    )
    uv = rng.uniform(-4, 4, (4, 2)).astype(np.float32)
    views, _ = lf.perspective_views(raw, grid, uv, kernel="gaussian")
    cut = 0.5 * np.hypot(10.1, 0.2) - 0.5
    ref = _gaussian_views_loop(
        raw.astype(np.float64), np.asarray(grid.centers, np.float64), uv.astype(np.float64), cut=cut
    )
    np.testing.assert_allclose(views, ref, rtol=1e-5, atol=1e-3)  # float32 weights and sums
    uv = rng.uniform(-0.5, 0.5, (4, 2)).astype(np.float32)  # taps cut only at weights < 1e-7
    yy, xx = np.mgrid[0:90, 0:110].astype(np.float32)
    ramp = 3.0 * xx + 2.0 * yy + 1.0
    views, _ = lf.perspective_views(ramp, grid, uv, kernel="gaussian")
    pos = np.asarray(grid.centers)[None] + uv[:, None, None, :]
    inner = np.all(
        (pos >= 4) & (pos <= np.array([110, 90]) - 5), -1
    )  # all 7×7 taps inside the image
    np.testing.assert_allclose(
        np.asarray(views)[inner], (3.0 * pos[..., 0] + 2.0 * pos[..., 1] + 1.0)[inner], atol=0.01
    )  # 0.01 / 3 px
    uv = np.array([[4.0, 0.0], [-3.0, 2.5], [2.8, -2.8], [0.0, -3.6]], np.float32)  # edge taps
    views, _ = lf.perspective_views(ramp, grid, uv, kernel="gaussian")
    pos = np.asarray(grid.centers)[None] + uv[:, None, None, :]
    inner = np.all((pos >= 4) & (pos <= np.array([110, 90]) - 5), -1)
    off = np.abs(np.asarray(views) - (3.0 * pos[..., 0] + 2.0 * pos[..., 1] + 1.0))[inner]
    print(f"ramp at the edge views: max |error| {off.max():.4f} (value units, 3 per px along x)")
    assert off.max() < EDGE_RAMP_TOL[0] and np.median(off) < EDGE_RAMP_TOL[1]
    with pytest.raises(ValueError, match="kernel"):
        lf.perspective_views(raw, grid, uv, kernel="cubic")


def test_shape_errors():
    grid = lf.LensletGrid("rectangular", (50, 50), (5, 5), [[10, 0], [0, 10]], n_s=4, n_t=4)
    with pytest.raises(ValueError, match="raw image shape"):
        lf.decode(np.zeros((40, 50)), grid)
    with pytest.raises(ValueError, match="odd"):
        lf.decode(np.zeros((50, 50)), grid, n_uv=4)
    with pytest.raises(ValueError, match=r"\(k, 2\)"):
        lf.perspective_views(np.zeros((50, 50)), grid, jnp.zeros(2))


@pytest.mark.realdata
def test_plenoptomos_letters(shared_data):
    folder = shared_data / "plenoptomos_letters"
    if not folder.is_dir():
        pytest.skip("plenoptomos_letters absent")
    read = lambda n: iio.imread(folder / n).astype(np.float32)  # noqa: E731
    white, dark, raw = (
        read("letters_ULF_M1_white.png"),
        read("letters_ULF_M1_dark.png"),
        read("letters_ULF_M1.png"),
    )
    grid = lf.fit_grid(white, dark)
    assert grid.kind == "rectangular"
    assert 46.0 < float(grid.pitch_px) < 50.0  # README: about 48 px per lenslet
    assert abs(float(grid.rotation)) < 0.05 and int(grid.valid.sum()) > 300
    # lattice model explains the measured centres to well under a pixel (real MLA, real noise)
    res = np.linalg.norm(np.asarray(grid.residual)[np.asarray(grid.valid)], axis=-1)
    assert np.median(res) < 0.3
    uv = jnp.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])
    views, _ = lf.perspective_views(raw, grid, uv, dark=dark, white=white)
    v = np.asarray(views)[:, np.asarray(grid.valid)]
    # the letters: strong contrast in the centre view, and neighbouring views see the same scene
    assert v[0].std() / v[0].mean() > 0.15
    for k in (1, 2):
        assert np.corrcoef(v[0], v[k])[0, 1] > 0.9
