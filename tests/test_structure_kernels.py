"""Structure kernels against analytic truth: RANSAC slope, IC-GN vs correlation on shifted
speckle images, smoothness-regularised fit, curvature of analytic surfaces, surface velocity,
points.csv round trip."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _helpers import FINAL_PASS
from hypothesis import given
from hypothesis import strategies as st
from scipy import ndimage

from lffsi_jax.calib import view_grid
from lffsi_jax.correlate import window_grid
from lffsi_jax.io.pointcloud import HEADER, read_points_csv, write_points_csv
from lffsi_jax.structure import (
    fit_polynomial,
    fit_smooth_surface,
    height_curvature,
    icgn_refine,
    measure_disparities,
    ransac_slope,
    surface_velocity,
)

UV = jnp.asarray(view_grid(5)[1:], jnp.float32)  # 80 views


@given(slope=st.floats(-1.2, 1.2), n_out=st.sampled_from([0, 10, 30]), seed=st.integers(0, 2**16))
def test_ransac_recovers_slope_with_outliers(slope, n_out, seed):
    rng = np.random.default_rng(seed)
    d = slope * np.asarray(UV) + rng.normal(0, 0.03, UV.shape)  # 0.03 microlens noise
    out = rng.choice(80, n_out, replace=False)
    d[out] += rng.choice([-1, 1], (n_out, 1)) * rng.uniform(0.6, 3.0, (n_out, 2))  # gross outliers
    valid = np.ones(80, bool)
    valid[rng.choice(80, 5, replace=False)] = False
    fit = ransac_slope(
        jnp.asarray(d, jnp.float32), UV, jnp.asarray(valid), jax.random.key(seed), threshold=0.2
    )
    # LS slope over ≥ 40 inliers with |uv| ≤ 5: σ_m = 0.03/√(Σ|b|²) ≈ 0.001; 0.01 is 10σ
    assert bool(fit.ok) and abs(float(fit.slope) - slope) < 0.01
    inl = np.asarray(fit.inliers)
    assert not inl[out].any()  # every gross outlier (≥ 0.6 off in each component) rejected
    assert inl.sum() >= 0.9 * (80 - n_out - 5)  # 3σ-noise of 0.03 stays far inside 0.2
    assert abs(float(fit.fraction) - inl.sum() / valid.sum()) < 1e-6  # of the usable (valid) views


def test_ransac_draw_is_jax_categorical(rng):
    """The flat Gumbel draw (fast to compile) picks the hypotheses of ``jax.random.categorical``
    bit for bit, vmapped over windows, with unusable views (-inf) and none usable (all 0)."""
    from lffsi_jax.structure._ransac import _draw

    logits = np.where(rng.random((40, 12)) < 0.3, -np.inf, 0.0).astype(np.float32)
    logits[0] = 0.0
    logits = jnp.asarray(logits)
    keys = jax.random.split(jax.random.key(3), 40)
    ours = jax.vmap(lambda k, lg: _draw(k, lg, 32))(keys, logits)
    ref = jax.vmap(lambda k, lg: jax.random.categorical(k, lg, shape=(32,)))(keys, logits)
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(ref))
    assert np.all(np.take_along_axis(np.asarray(logits), np.asarray(ours), 1) == 0)  # usable
    assert len(np.unique(np.asarray(ours)[0])) > 6  # spread over the views, not one index


def test_ransac_flags_empty_and_nan():
    d = jnp.full((80, 2), jnp.nan)
    fit = ransac_slope(d, UV, jnp.ones(80, bool), jax.random.key(0))
    assert not bool(fit.ok) and float(fit.n_inliers) == 0


def _speckle(rng, shape, n_dots=60):
    img = np.zeros(shape)
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    for _ in range(n_dots):
        cy, cx, r = rng.uniform(0, shape[0]), rng.uniform(0, shape[1]), rng.uniform(2.5, 4.5)
        img = np.maximum(img, 1 / (1 + np.exp((np.hypot(yy - cy, xx - cx) - r) / 0.5)))
    return img


def test_icgn_matches_or_beats_correlation(rng):
    """Speckle image (dots of 5–9 px, as the paper's) shifted by known subpixel amounts
    (SciPy Fourier shift = exact band-limited translation)."""
    ref = _speckle(rng, (64, 96), 90)
    shifts = rng.uniform(-3, 3, (8, 2))
    views = np.stack([ndimage.fourier_shift(np.fft.fft2(ref), s) for s in shifts])
    views = np.real(np.fft.ifft2(views)) + rng.normal(0, 0.01, views.shape)
    ref_j, views_j = jnp.asarray(ref, jnp.float32), jnp.asarray(views, jnp.float32)
    dis = measure_disparities(ref_j, views_j, windows=(32, 16, 16), overlaps=(16, 8, 8))
    g = window_grid(ref.shape, 16, 8)
    # windows whose match lies inside the view (|shift| ≤ 3 px): the periodic shift wraps content
    # at the edges, which the correlation's border mask drops and IC-GN does not
    inner = (
        (np.asarray(dis.st)[:, 0] > 12)
        & (np.asarray(dis.st)[:, 0] < 84)
        & (np.asarray(dis.st)[:, 1] > 12)
        & (np.asarray(dis.st)[:, 1] < 52)
    )
    truth = shifts[None, :, ::-1]  # (Δs, Δt) = (col, row)
    err_c = np.asarray(dis.disparity)[inner] - truth
    px = jnp.stack([dis.disparity[..., 1], dis.disparity[..., 0]], -1)
    res = icgn_refine(ref_j, views_j, px, g)
    err_i = np.asarray(res.disp)[inner][..., ::-1] - truth
    rms_c, rms_i = np.sqrt(np.nanmean(err_c**2)), np.sqrt(np.nanmean(err_i**2))
    med_c, p90_c = np.nanpercentile(np.abs(err_c), [50, 90])
    med_i, p90_i = np.nanpercentile(np.abs(err_i), [50, 90])
    print(
        f"|disparity error| median / p90 / RMS: correlation {med_c:.4f} / {p90_c:.4f} / "
        f"{rms_c:.4f} px, IC-GN {med_i:.4f} / {p90_i:.4f} / {rms_i:.4f} px, "
        f"converged {np.asarray(res.converged)[inner].mean():.2f}"
    )
    assert np.asarray(res.converged)[inner].mean() > 0.9
    # typical (median) error: IC-GN ≲ 0.006 px on this noise-0.01 speckle, at most the
    # correlation's; the 90th percentile (windows with one or two dots) not worse either
    assert med_i < 0.008 and med_i <= med_c and p90_i <= 1.1 * p90_c


def test_border_mask_removes_edge_bias(rng):
    """Views cut from a larger speckle image shifted by 4.6 px (not periodic): at the border
    columns part of each reference window's match lies outside the view. With the final-pass
    border mask those windows are as accurate as interior ones; without it (the deformation
    repeats the edge pixels) they are biased."""
    big = _speckle(rng, (64, 128), 120)
    shift = np.array([0.0, 4.6])  # (row, col) px
    moved = np.real(
        np.fft.ifft2(ndimage.fourier_shift(np.fft.fft2(big), shift))
    )  # moved(x) = big(x - d)
    ref, view = big[:, 16:112], moved[:, 16:112]
    ref_j = jnp.asarray(ref + rng.normal(0, 0.01, ref.shape), jnp.float32)
    view_j = jnp.asarray(view + rng.normal(0, 0.01, view.shape), jnp.float32)[None]
    errs = {}
    for mask in (False, True):
        dis = measure_disparities(
            ref_j, view_j, windows=(32, 16, 16), overlaps=(16, 8, 8), mask_outside=mask
        )
        col = np.asarray(dis.st)[:, 0]
        e = np.asarray(dis.disparity)[:, 0, 0] - shift[1]
        ok = np.asarray(dis.valid)[:, 0]
        errs[mask] = (
            np.nanmedian(np.abs(e[ok & (col > 85)])),
            np.nanmedian(np.abs(e[ok & (col > 20) & (col < 76)])),
        )
    edge_off, inner_off = errs[False]
    edge_on, inner_on = errs[True]
    print(
        f"median |error| px, right-edge / interior windows: "
        f"mask off {edge_off:.4f} / {inner_off:.4f}, "
        f"on {edge_on:.4f} / {inner_on:.4f}"
    )
    # interior windows are unaffected by the mask (every match inside); the edge windows (4.6 of
    # 16 px outside) go from biased (0.135 px measured) to near interior accuracy (0.033 vs
    # 0.011 px)
    assert abs(inner_on - inner_off) < 1e-3
    assert edge_on < 3 * inner_on + 0.01 and edge_on < 0.5 * edge_off


def test_smooth_fit_reduces_noise(rng):
    n = 600
    xy = rng.uniform(-5, 5, (n, 2))
    truth = 8 + 0.04 * xy[:, 0] ** 2 - 0.02 * xy[:, 0] * xy[:, 1] + 0.1 * xy[:, 1]
    z = truth + rng.normal(0, 0.05, n)
    z[:15] += rng.choice([-1, 1], 15) * rng.uniform(1, 3, 15)  # outliers
    xyz = jnp.asarray(np.c_[xy, z], jnp.float32)
    hg = fit_smooth_surface(xyz, jnp.ones(n), (20, 20), jnp.asarray(1.0))
    err = np.asarray(hg(jnp.asarray(xy, jnp.float32))) - truth
    print(f"noise 0.05 mm → smooth-fit RMS {np.sqrt(np.mean(err[15:] ** 2)):.4f} mm")
    # ~600 points on 400 nodes averaged by the smoothness term: at least 2× below the noise
    assert np.sqrt(np.mean(err[15:] ** 2)) < 0.025
    assert np.asarray(hg.outlier)[:15].all() and np.asarray(hg.outlier)[15:].mean() < 0.02
    poly, out = fit_polynomial(xyz, jnp.ones(n), 2)
    perr = np.asarray(poly(jnp.asarray(xy, jnp.float32))) - truth
    assert (
        np.sqrt(np.mean(perr[15:] ** 2)) < 0.015 and np.asarray(out)[:15].all()
    )  # exact model, 6 terms


@pytest.mark.parametrize("kind", ["sphere", "cylinder", "paraboloid"])
def test_curvature_of_analytic_surfaces(kind):
    x = np.linspace(-3, 3, 121)
    y = np.linspace(-2, 2, 81)
    gx, gy = np.meshgrid(x, y)
    r, a, b = 20.0, 0.05, -0.02
    if kind == "sphere":
        z, k1, k2 = -np.sqrt(r**2 - gx**2 - gy**2), np.full_like(gx, 1 / r), np.full_like(gx, 1 / r)
    elif kind == "cylinder":
        z, k1, k2 = -np.sqrt(r**2 - gx**2), np.full_like(gx, 1 / r), np.zeros_like(gx)
    else:  # z = a x² + b y²: analytic principal curvatures from H and K of a Monge patch
        z = a * gx**2 + b * gy**2
        p, q, w2 = 2 * a * gx, 2 * b * gy, 1 + 4 * a**2 * gx**2 + 4 * b**2 * gy**2
        kk = 4 * a * b / w2**2
        hh = (2 * a * (1 + q**2) + 2 * b * (1 + p**2)) / (2 * w2**1.5)
        k1, k2 = hh + np.sqrt(hh**2 - kk), hh - np.sqrt(hh**2 - kk)
    with jax.enable_x64(True):
        c = height_curvature(jnp.asarray(z), x[1] - x[0], y[1] - y[0])
        got1, got2, kmax = (np.asarray(c[k])[2:-2, 2:-2] for k in ("k1", "k2", "k_max"))
    k1, k2 = k1[2:-2, 2:-2], k2[2:-2, 2:-2]
    # central differences, h = 0.05 mm: O(h² f'''') ≈ 1e-5 relative on these smooth surfaces
    np.testing.assert_allclose(got1, k1, atol=2e-4 * np.abs(k1).max() + 1e-8)
    np.testing.assert_allclose(got2, k2, atol=2e-4 * np.abs(k1).max() + 1e-8)
    np.testing.assert_allclose(
        kmax, np.where(np.abs(k1) >= np.abs(k2), k1, k2), atol=2e-4 * np.abs(k1).max() + 1e-8
    )


def test_surface_velocity_of_translating_plate():
    t = np.arange(7) * 0.01  # s
    v = 12.5  # mm/s
    heights = (-3.0 + v * t)[:, None, None] + 0.1 * np.random.default_rng(0).random((1, 4, 5))
    vel = np.asarray(surface_velocity(jnp.asarray(heights, jnp.float32), 0.01))
    np.testing.assert_allclose(vel, v, rtol=1e-4)  # exact for linear motion (float32 round-off)
    acc = 2.0 * t**2  # z = t² → dz/dt = 2t (second-order differences are exact for quadratics)
    np.testing.assert_allclose(
        np.asarray(surface_velocity(jnp.asarray(acc[:, None]), 0.01))[:, 0], 4.0 * t, atol=1e-5
    )
    two = np.asarray(surface_velocity(jnp.asarray(heights[:2], jnp.float32), 0.01))
    np.testing.assert_allclose(
        two, v, rtol=1e-4
    )  # two surfaces: the first-order difference, both frames
    with pytest.raises(ValueError, match="at least 2"):
        surface_velocity(jnp.zeros((1, 3)), 0.01)


def test_points_csv_round_trip(tmp_path, rng):
    xyz = rng.normal(0, 5, (20, 3))
    res, conf = rng.uniform(0, 0.1, 20), rng.uniform(0, 1, 20)
    valid = rng.random(20) > 0.3
    xyz[3] = np.nan
    valid[3] = True  # NaN points are never written even when flagged valid
    path = write_points_csv(tmp_path / "points.csv", xyz, res, conf, valid)
    assert path.read_text().splitlines()[0] == HEADER == "x_mm,y_mm,z_mm,residual,confidence"
    back = read_points_csv(path)
    keep = valid & np.all(np.isfinite(xyz), 1)
    np.testing.assert_allclose(back["xyz"], xyz[keep], atol=1e-6)  # 6 decimals written
    np.testing.assert_allclose(back["confidence"], conf[keep], rtol=1e-5)
    assert not list(tmp_path.glob(".*tmp*"))  # atomic: no temporary left
    (tmp_path / "bad.csv").write_text("x,y,z\n1,2,3\n")
    with pytest.raises(ValueError, match=r"bad\.csv: header"):
        read_points_csv(tmp_path / "bad.csv")


# ---------------------------------------------------------------- window information, location
def test_window_information_centroid_and_texture(rng):
    """Unweighted windows: the information centroid of one radially symmetric dot is its
    centre (by symmetry of |∇I|²); a straight edge constrains nothing along it (smallest
    structure-tensor eigenvalue 0), a random texture about 1, a blank window 0."""
    from lffsi_jax.structure._disparity import window_information

    yy, xx = np.mgrid[0:32, 0:48].astype(np.float64)
    centre = np.array([7.3, 24.6])  # (row, col), wholly inside the window with origin (0, 16)
    dot = 1 / (1 + np.exp((np.hypot(yy - centre[0], xx - centre[1]) - 3.0) / 0.6))
    dot[dot < 1e-6] = 0.0  # the rest of the frame blank
    grid = window_grid(dot.shape, 16, 0)  # 2 × 3 windows of 16 px
    cen, tex = window_information(jnp.asarray(dot, jnp.float32), grid, None)
    np.testing.assert_allclose(np.asarray(cen)[0, 1], centre, atol=0.02)
    np.testing.assert_allclose(
        np.asarray(cen)[1, 0], grid.positions()[1, 0], atol=1e-5
    )  # blank: the centre
    assert float(tex[1, 0]) == 0.0
    edge = np.broadcast_to((xx > 23.5).astype(np.float64), dot.shape) * 1.0
    _, tex_e = window_information(jnp.asarray(edge, jnp.float32), grid, None)
    assert (
        float(jnp.max(tex_e)) < 1e-6 and float(tex[0, 1]) > 1.0
    )  # the dot: all the frame's texture
    noise = ndimage.gaussian_filter(rng.normal(size=(64, 96)), 1.5)
    _, tex_n = window_information(
        jnp.asarray(noise, jnp.float32), window_grid(noise.shape, 16, 8), "blackman"
    )
    assert 0.3 < float(jnp.median(tex_n)) < 1.5


def test_centroid_location_absorbs_predictor_error(rng):
    """The reference-fixed final pass, given a predictor with grid-scale errors (true field of
    a 1–2 % disparity gradient at the window centres + 0.1 px noise): read at the windows'
    information centroids the result is closer to the truth than read at the centres, where
    the predictor error's variation between centre and texture stays in (module doc, 4.)."""
    from lffsi_jax.structure._disparity import _final_pass, window_information

    shape, n_dots = (64, 96), 30
    cy, cx = rng.uniform(0, shape[0], n_dots), rng.uniform(0, shape[1], n_dots)
    r = rng.uniform(2.5, 4.5, n_dots)
    d0, g_r, g_c = np.array([0.4, 1.3]), 0.01, 0.02  # D(p) = d0 + (g_r, g_c)·x_col, x = p + D(p)

    def render(yy, xx):
        img = np.zeros(yy.shape)
        for y, x, rr in zip(cy, cx, r, strict=True):
            img = np.maximum(img, 1 / (1 + np.exp((np.hypot(yy - y, xx - x) - rr) / 0.5)))
        return img

    def truth(p):  # displacement (row, col) of the reference point p
        x_col = (p[..., 1] + d0[1]) / (1 - g_c)
        return np.stack([d0[0] + g_r * x_col, x_col - p[..., 1]], -1)

    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    ref = jnp.asarray(render(yy, xx), jnp.float32)
    view = jnp.asarray(
        render(yy - d0[0] - g_r * xx, xx - d0[1] - g_c * xx), jnp.float32
    )  # view(p + D(p)) = ref(p)
    grid = window_grid(shape, 16, 8)
    pos = grid.positions()
    pred = jnp.asarray(truth(pos) + rng.normal(0, 0.1, (*grid.counts, 2)), jnp.float32)
    cen, tex = window_information(ref, grid, "blackman")
    opts = FINAL_PASS
    rms = {}
    for name, at, where in (("centre", None, pos), ("centroid", cen, np.asarray(cen))):
        d, _, _, valid = _final_pass(ref, view, pred, grid, at=at, **opts)
        ok = np.asarray(valid) & (np.asarray(tex) > 0.1)
        rms[name] = np.sqrt(np.mean((np.asarray(d) - truth(where))[ok] ** 2))
    print(
        f"final-pass RMS error with a 0.1-px noisy predictor: centre {rms['centre']:.4f}, "
        f"centroid {rms['centroid']:.4f} px"
    )
    # measured over seeds: centre 0.041–0.049, centroid 0.032–0.039 px
    assert rms["centroid"] < 0.9 * rms["centre"] and rms["centroid"] < 0.05


# ---------------------------------------------------------------- point-cloud outlier test
def _plane_cloud(rng, counts=(7, 11), tilt=(0.8, -0.5), noise=0.005, jitter=3.0):
    rows, cols = counts
    gy, gx = np.mgrid[0:rows, 0:cols].astype(np.float64) * 1.2
    x = (gx + rng.uniform(-0.15, 0.15, gx.shape) * jitter / 3).ravel()
    y = (gy + rng.uniform(-0.15, 0.15, gy.shape) * jitter / 3).ravel()
    z = 10.0 + tilt[0] * x + tilt[1] * y + rng.normal(0, noise, x.size)
    return np.stack([x, y, z], -1)


def test_plane_outlier_test_flags_outliers_not_inclined_edges(rng):
    """Points of an inclined plane (gradient 0.8 and 0.5 per mm) at jittered positions, with
    gaps and three injected outliers: exactly those three are flagged, none of the border or
    gap neighbours (whose neighbourhoods are one-sided)."""
    from lffsi_jax.structure._outliers import plane_outlier_test

    xyz = _plane_cloud(rng)
    valid = np.ones(len(xyz), bool)
    valid[[15, 40, 41, 60]] = False
    bad = np.array([0, 23, 52])  # a corner, an interior point, one next to a gap
    xyz[bad, 2] += np.array([0.3, -0.2, 0.25])
    out, res = plane_outlier_test(jnp.asarray(xyz), jnp.asarray(valid), (7, 11), eps=0.01)
    out = np.asarray(out)
    assert set(np.where(out)[0]) == set(bad)
    assert not out[~valid].any() and np.all(np.isnan(np.asarray(res)[~valid]))


@given(a=st.floats(-5, 5), b=st.floats(-1, 1), c=st.floats(-1, 1), seed=st.integers(0, 2**16))
def test_plane_outlier_test_is_invariant_to_adding_a_plane(a, b, c, seed):
    """Property: adding any plane a + b x + c y to the depths changes no residual (up to
    float32 rounding of the depths, ~1e-5 mm against the 0.01 mm noise level) and no flag."""
    from lffsi_jax.structure._outliers import plane_outlier_test

    rng = np.random.default_rng(seed)
    xyz = _plane_cloud(rng, noise=0.02)
    xyz[rng.choice(len(xyz), 4, replace=False), 2] += rng.choice([-1, 1], 4) * rng.uniform(
        0.05, 0.5, 4
    )
    valid = jnp.asarray(rng.random(len(xyz)) > 0.15)
    moved = xyz.copy()
    moved[:, 2] += a + b * xyz[:, 0] + c * xyz[:, 1]
    o0, r0 = (np.asarray(a) for a in plane_outlier_test(jnp.asarray(xyz), valid, (7, 11), eps=0.01))
    o1, r1 = (
        np.asarray(a) for a in plane_outlier_test(jnp.asarray(moved), valid, (7, 11), eps=0.01)
    )
    np.testing.assert_allclose(r1, r0, rtol=1e-3, atol=5e-3)
    clear = ~(np.abs(r0 - 2.0) < 0.02)  # not at the threshold itself
    assert np.array_equal(o0[clear], o1[clear])


def test_window_information_ignores_nan_pixels(rng):
    """NaN pixels (unlit lenslets) give no texture where they are and do not poison the frame's
    normalisation: the other windows keep their values."""
    from lffsi_jax.structure._disparity import window_information

    img = ndimage.gaussian_filter(rng.normal(size=(48, 64)), 1.5).astype(np.float32)
    grid = window_grid(img.shape, 16, 0)
    _, clean = window_information(jnp.asarray(img), grid, "blackman")
    holed = img.copy()
    holed[:16, :16] = np.nan
    _, tex = window_information(jnp.asarray(holed), grid, "blackman")
    tex, clean = np.asarray(tex), np.asarray(clean)
    assert np.all(np.isfinite(tex)) and tex[0, 0] < 0.1 * np.median(clean)
    # the other windows: the same up to the frame mean, which lost one window's energy
    ratio = tex[1:, 1:] / clean[1:, 1:]
    assert np.allclose(ratio, ratio.mean(), rtol=1e-4) and 0.9 < ratio.mean() < 1.3
