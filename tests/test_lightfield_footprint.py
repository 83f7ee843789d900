"""Where a decoded view looks from: ``lightfield.footprint_uv`` against an independent NumPy
reference, and the disparity of decoded views of a plane on a hexagonal camera with 11.5 px per
lenslet, where the σ 0.7 px Gaussian kernel's footprint reaches the microimage edge."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax.calib import Calibration, view_grid
from lffsi_jax.lightfield import LensletGrid, aperture_radius, footprint_uv, perspective_views
from lffsi_jax.optics import crop, phantom_veo4k, project, render_surface
from lffsi_jax.structure._frames import bundle_uv
from lffsi_jax.synth import Plate, UniformTexture


def _reference_centroid(u, kernel, radius, frac, n=64, mirror=True):
    """Light centroid of one footprint, NumPy: explicit kernel weights over the pixels around
    centre + u (Gaussian: times a ramp from 1 at radius − 1.5 px to 0 at the radius, of the
    larger of the distances of the pixel's centre and of its mirror image about centre + u from
    the microimage centre), each pixel's lit area and its centroid by n × n sub-pixel samples
    of the disk."""
    pos = np.asarray(frac, float) + np.asarray(u, float)  # centre at frac, sample at pos
    x0 = np.round(pos)
    offs = np.arange(-3, 4)
    if kernel == "gaussian":
        w1 = [np.exp(-0.5 * ((x0[a] + offs - pos[a]) / 0.7) ** 2) for a in range(2)]
    else:
        w1 = [np.clip(1 - np.abs(x0[a] + offs - pos[a]), 0, None) for a in range(2)]
    sub = (np.arange(n) + 0.5) / n - 0.5
    num, den = np.zeros(2), 0.0
    for j, wy in zip(offs, w1[1], strict=True):
        for i, wx in zip(offs, w1[0], strict=True):
            r = np.hypot(x0[0] + i - frac[0], x0[1] + j - frac[1])
            if mirror:  # (False: the one-sided taper of the earlier kernel)
                r = max(
                    r, np.hypot(2 * pos[0] - x0[0] - i - frac[0], 2 * pos[1] - x0[1] - j - frac[1])
                )
            taper = np.clip((radius - r) / 1.5, 0, 1) if kernel == "gaussian" else 1.0
            if wx * wy * taper == 0:
                continue
            xs = x0[0] + i + sub[None, :] - frac[0]
            ys = x0[1] + j + sub[:, None] - frac[1]
            lit = (xs**2 + ys**2 <= radius**2).astype(float)
            den += wx * wy * taper * lit.mean()
            num += wx * wy * taper * np.array([(lit * xs).mean(), (lit * ys).mean()])
    return num / den


@pytest.mark.parametrize("kernel", ["bilinear", "gaussian"])
def test_footprint_centroid_matches_numpy_reference(kernel):
    uv = np.array([[0.0, 0.0], [2.0, 1.0], [4.0, 0.0], [4.0, 2.0], [-3.0, -3.0]])
    radius = 5.75
    got = np.asarray(footprint_uv(uv, kernel, radius))
    g = (np.arange(8) + 0.5) / 8
    fr = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    fr = fr - np.round(fr)
    ref = np.mean([[_reference_centroid(u, kernel, radius, f) for u in uv] for f in fr], axis=0)
    # 6 × 6 sub-pixel samples (ours) vs 64 × 64 (reference): lit areas agree to ~1e-3 px²
    np.testing.assert_allclose(got, ref, atol=2e-3)
    np.testing.assert_allclose(got[:2], uv[:2], atol=2e-3)  # inside the disk: the nominal uv
    if kernel == "gaussian":  # at the edge: symmetric, so ≤ 0.3 % inside (the lit area's edge)
        assert np.hypot(*got[3]) > 0.997 * np.hypot(*uv[3])
        one_sided = np.mean(
            [_reference_centroid(uv[3], kernel, radius, f, mirror=False) for f in fr], 0
        )
        assert np.hypot(*one_sided) < 0.99 * np.hypot(*uv[3])  # the earlier kernel: > 1 % inside


def _hex_camera():
    """Phantom-like hexagonal camera (60 mm, M −0.5) with 11.5 px per lenslet, 20 × 16 lenslets."""
    cam = phantom_veo4k(-0.5)
    pp = cam.lattice.pitch * cam.microimage_scale * cam.relay / 11.5
    return crop(cam.replace(pixel_pitch=pp), 20, 16)


def _model_grid(cam) -> LensletGrid:
    c = np.asarray(cam.microimage_centers(), np.float64)
    e_s = c[0, 1] - c[0, 0]
    e_t = c[1, 0] - c[0, 0] - 0.5 * e_s  # rows 0 / 1 sit at s − ¼ / s + ¼
    return LensletGrid(
        "hexagonal", (cam.height_px, cam.width_px), c[0, 0] + 0.25 * e_s, np.stack([e_s, e_t]), c
    )


class _Ramp(eqx.Module):
    """Radiance 1 + x / 20 mm: a view's value is linear in where its rays meet the plate."""

    def value_xy(self, xi, eta):
        return 1.0 + xi / 20.0


@pytest.fixture(scope="module")
def hex_ramp():
    """The hexagonal camera, its model grid, and a ramp and a flat plate at 15 mm (16 spp)."""
    cam = _hex_camera()
    key = jax.random.key(0)
    with jax.numpy_rank_promotion("allow"):
        ramp = render_surface(cam, Plate(15.0, _Ramp()), key, samples_per_pixel=16)
        flat = render_surface(cam, Plate(15.0, UniformTexture(1.0)), key, samples_per_pixel=16)
    return cam, _model_grid(cam), ramp, flat, 15.0


def test_hex_gaussian_views_disparity_scale_after_footprint_correction(hex_ramp):
    cam, grid, ramp, flat, z0 = hex_ramp
    assert abs(float(cam.pixels_per_lenslet) - 11.5) < 1e-3
    uv = view_grid(4.6)
    ring = np.hypot(uv[:, 0], uv[:, 1]) > 4.0  # the outer views, whose footprint meets the edge
    # devignetted by the flat plate: a view pixel holds 1 + x̄/20, x̄ the footprint's mean plate x
    views, st = perspective_views(ramp, grid, uv, white=flat, kernel="gaussian", resample=1)
    v = np.asarray(views)[:, 3:-3, 3:-3]
    s = np.asarray(st)[3:-3, 3:-3, 0]
    g = np.polyfit(s.ravel(), v[0].ravel(), 1)[0]  # d(value)/ds of the centre view
    d_meas = -(v - v[:1]).reshape(len(uv), -1).mean(1) / g  # view disparity along s, lenslets
    p = jnp.asarray([0.0, 0.0, z0])
    d_true = lambda q: (  # noqa: E731
        np.asarray(jax.vmap(lambda w: project(cam, p, w))(jnp.asarray(q, jnp.float32)))[:, 0]
        - float(project(cam, p, jnp.zeros(2))[0])
    )
    cal = Calibration(grid, None, {}, "", {}, "bilinear", aperture_radius(flat, grid))
    assert abs(cal.aperture_radius_px - 5.75) < 0.1  # the disk of an f-number-matched camera
    sel = ring & (np.abs(uv[:, 0]) >= 3)
    old = d_meas[sel] / d_true(uv)[sel] - 1  # nominal (u, v): the old path
    new = d_meas[sel] / d_true(bundle_uv(cal, uv, "gaussian"))[sel] - 1
    # measured with the one-sided taper: nominal −1.9 % (|uv| 4) … −4.0 % (|uv| 4.5), corrected
    # +0.15 … −0.23 %; with the symmetric window nominal −0.04 … −0.33 % (mean −0.17 %)
    print(
        f"disparity scale error, nominal {old.mean():+.4f}, footprint-corrected {new.mean():+.4f}"
    )
    assert abs(np.mean(old)) < 0.004
    assert abs(np.mean(new)) < 0.002 and np.max(np.abs(new)) < 0.005


def test_hex_gaussian_outer_views_look_from_one_place_in_every_lenslet(hex_ramp):
    """The view position of the outer views must not jitter from lenslet to lenslet: a hard cut
    of the Gaussian's taps at the microimage edge dropped or kept an edge pixel depending on the
    fractional lenslet centre (11.5 px pitch: two phases along s, two more across rows), a
    fixed-pattern disparity noise that no window averages away. On the ramp plate each view
    pixel's disparity follows from its value; its scatter over the lenslets is that jitter (plus
    the renderer's sampling noise, the scatter of the inner views)."""
    cam, grid, ramp, flat, z0 = hex_ramp
    uv = view_grid(4.6)
    views, st = perspective_views(ramp, grid, uv, white=flat, kernel="gaussian", resample=1)
    v = np.asarray(views)[:, 3:-3, 3:-3]
    s = np.asarray(st)[3:-3, 3:-3, 0]
    g = np.polyfit(s.ravel(), v[0].ravel(), 1)[0]
    d = -(v - v[:1]).reshape(len(uv), -1) / g  # per-lenslet disparity along s, lenslets
    p = jnp.asarray([0.0, 0.0, z0])
    eff = np.asarray(footprint_uv(uv, "gaussian", aperture_radius(flat, grid), grid))
    d_true = np.asarray(jax.vmap(lambda w: project(cam, p, w))(jnp.asarray(eff)))[:, 0]
    d_true = d_true - float(project(cam, p, jnp.zeros(2))[0])  # where the footprints look from
    du = float(project(cam, p, jnp.asarray([1.0, 0.0]))[0]) - float(
        project(cam, p, jnp.zeros(2))[0]
    )
    r = np.hypot(uv[:, 0], uv[:, 1])
    ring = (np.abs(r - 4.47) < 0.1) & (np.abs(uv[:, 0]) >= 4)
    jitter = {q: float(np.median(np.std(d[np.abs(r - q) < 0.1], 1))) / abs(du) for q in (2, 4.47)}
    print(f"view-position jitter over the lenslets, px: {jitter}")
    # the views do see the plate's disparity (a constant view would have no jitter either)
    np.testing.assert_allclose(np.median(d[ring], 1), d_true[ring], rtol=0.01)
    # measured, px (|uv| = 2 / 4.47): hard cut 0.0168 / 0.0363, 1.5 px ramp 0.0168 / 0.0196;
    # 0.0168 is the render's sampling noise. Bar: 0.026, 25 % above the ramp, 28 % below the cut
    assert jitter[4.47] < 0.026


def _footprint_moments(weights, centers, u):
    """Mean over the lenslets of the footprint's mean offset from the sample position and its
    third central moment along u (px, px³): ``weights`` (H, W) is the sum of the lenslets'
    normalised tap weights (each within its own microimage), assigned to the nearest centre."""
    from scipy.spatial import cKDTree

    h, w = weights.shape
    yy, xx = np.mgrid[0:h, 0:w]
    px = np.c_[xx.ravel(), yy.ravel()].astype(float)
    _, idx = cKDTree(centers).query(px)
    rhat = np.asarray(u, float) / np.hypot(*u)
    dr = (px - centers[idx] - u) @ rhat
    wt = weights.ravel()
    n = len(centers)
    tot = np.bincount(idx, wt, n)
    mu = np.bincount(idx, wt * dr, n) / tot
    m3 = np.bincount(idx, wt * (dr - mu[idx]) ** 3, n) / tot
    return float(mu.mean()), float(m3.mean())


def _one_sided_moments(u, centers, radius, sigma=0.7):
    """The same moments of the one-sided taper (the kernel before the symmetric window), NumPy."""
    mus, m3s = [], []
    rhat = np.asarray(u, float) / np.hypot(*u)
    for c in centers:
        pos = c + u
        x0 = np.round(pos)
        xx, yy = np.meshgrid(x0[0] + np.arange(-3, 4), x0[1] + np.arange(-3, 4))
        r = np.hypot(xx - c[0], yy - c[1])
        g = np.exp(-0.5 * ((xx - pos[0]) ** 2 + (yy - pos[1]) ** 2) / sigma**2)
        wt = g * np.clip((radius + 0.5 - r) / 1.5, 0, 1)
        wt = wt / wt.sum()
        dr = (xx - pos[0]) * rhat[0] + (yy - pos[1]) * rhat[1]
        mus.append((wt * dr).sum())
        m3s.append((wt * (dr - mus[-1]) ** 3).sum())
    return float(np.mean(mus)), float(np.mean(m3s))


@settings(deadline=None, max_examples=6)
@given(
    pitch=st.floats(10.3, 14.1),
    angle=st.floats(0.0, 2 * np.pi),
    edge=st.floats(1.0, 2.0),  # the view's room to the taper's end (half the pitch), px
)
def test_outer_view_footprints_are_symmetric_over_the_lenslets(pitch, angle, edge):
    """The Gaussian kernel's window is symmetric about the sample position
    (``_sample.symmetric_taper``), so over the lenslets' fractional positions an outer view's
    footprint has no mean offset and no skew along u: its light centroid is its peak, whatever
    the depth blur (RESULTS.md, "Symmetric view footprints"). The tap weights are the
    decode's own (the gradient of the views with respect to the raw image). The one-sided taper
    it replaced: offset −0.09 … −0.38 px, third moment ≈ −0.05 px³."""
    n, rot = 16, 0.03  # a slight rotation spreads the centres' fractional positions
    radius = 0.5 * pitch - 0.5  # the decode's taper radius (zero at half the pitch)
    u = (radius + 0.5 - edge) * np.array([np.cos(angle), np.sin(angle)])
    shape = (int((n + 3) * pitch), int((n + 3) * pitch))
    basis = pitch * np.array([[np.cos(rot), np.sin(rot)], [-np.sin(rot), np.cos(rot)]])
    grid = LensletGrid("rectangular", shape, (1.5 * pitch, 1.5 * pitch), basis, n_s=n, n_t=n)
    uvj = jnp.asarray(u[None], jnp.float32)
    total = lambda raw: perspective_views(raw, grid, uvj, kernel="gaussian", resample=1)[0].sum()  # noqa: E731
    weights = np.asarray(jax.grad(total)(jnp.zeros(shape, jnp.float32)), float)
    centers = np.asarray(grid.centers, float).reshape(-1, 2)
    mu, m3 = _footprint_moments(weights, centers, u)
    one_mu, one_m3 = _one_sided_moments(u, centers, radius)
    print(f"|u| {np.hypot(*u):.2f}: offset {mu:+.4f}, m3 {m3:+.5f}; one-sided {one_mu:+.4f}")
    assert abs(mu) < 0.01 and abs(m3) < 0.015
    assert one_mu < -0.05 and one_m3 < -0.02  # the bars tell the two kernels apart
