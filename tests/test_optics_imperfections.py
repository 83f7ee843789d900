"""Camera imperfections in the differentiable model: main-lens distortion (trace, pixel ray and
projection, gradients), cos⁴ natural vignetting, lenslet jitter and transmission, and the
surface renderer's sampling patterns — each against an independent expectation."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax import optics as o
from lffsi_jax import synth
from lffsi_jax.io.camera_file import camera_from_dict, camera_to_dict
from lffsi_jax.optics._trace import pixel_ray_xy, trace_xy

K1, K2 = 1e-4, -1e-7  # mm⁻², mm⁻⁴: 0.3 mm (4 lenslets) radial shift 15 mm off axis


def off_axis(n_s=8, n_t=6, center=(160, 110), **kw):
    """A small crop ~15 mm off the optical axis (where distortion and cos⁴ are large)."""
    return o.crop(o.imperx_b6620(), n_s, n_t, center=center).replace(**kw)


def white(cam, key, n=16, **kw):
    return o.render_surface(
        cam, synth.Plate(0.0, synth.UniformTexture()), key, samples_per_pixel=n, **kw
    )


def as_f64(tree):
    return jax.tree.map(lambda x: x.astype(jnp.float64) if eqx.is_inexact_array(x) else x, tree)


def test_lattice_replace_changes_only_what_is_given():
    lat = o.Lattice("hexagonal", 5, 4, 0.077, rotation=0.01, offset=(0.1, -0.2))
    jit = np.full((4, 5, 2), 0.003, np.float32)
    new = lat.replace(jitter=jit)
    assert new.jitter is not None and np.array_equal(np.asarray(new.jitter), jit)
    assert lat.jitter is None  # the original is unchanged
    for name in ("kind", "n_s", "n_t", "pitch", "rotation", "offset", "transmission"):
        assert np.array_equal(np.asarray(getattr(new, name)), np.asarray(getattr(lat, name)))
    with pytest.raises(ValueError, match="jitter must have shape"):
        lat.replace(jitter=np.zeros((5, 4, 2)))  # the constructor's checks run again
    with pytest.raises(ValueError, match=r"unknown argument.*'pitches'"):
        lat.replace(pitches=0.1)


def test_neutral_imperfections_change_nothing(key):
    """Zero distortion and unit transmission given explicitly render like a perfect camera (the
    default None costs nothing; explicit neutral arrays take the other code path); zero jitter
    takes the Voronoi-cell estimator, equal in expectation."""
    cam = off_axis()
    lat = cam.lattice

    def with_lattice(**kw):
        return cam.replace(
            distortion=(0.0, 0.0),
            lattice=lat.replace(transmission=np.ones((lat.n_t, lat.n_s)), **kw),
        )

    a = np.asarray(white(cam, key))
    b = np.asarray(white(with_lattice(), key))
    # the same rays: float32 re-association of the distorted landing point is ulp-level
    np.testing.assert_allclose(b, a, atol=2e-6)
    assert float(a.mean()) > 0.3  # lit, so the comparison is not vacuous
    c = np.asarray(white(with_lattice(jitter=np.zeros((lat.n_t, lat.n_s, 2))), key))
    # other rays where two microimages touch (the two-lenslet choice at the rims): per-microimage
    # light agrees within the 16-ray noise, and so does the whole image
    centres = np.asarray(cam.microimage_centers()).reshape(-1, 2)
    rows, cols = np.indices(a.shape)
    label = np.argmin(
        (cols[..., None] - centres[:, 0]) ** 2 + (rows[..., None] - centres[:, 1]) ** 2, axis=-1
    )
    per_lens = [np.bincount(label.ravel(), x.ravel()) for x in (a, c)]
    assert abs(c.sum() / a.sum() - 1) < 3e-3 and np.abs(per_lens[1] / per_lens[0] - 1).max() < 0.02


def test_projection_moves_radially_by_k1_r3_plus_k2_r5():
    with jax.enable_x64(True):
        cam = as_f64(off_axis())
        dist = cam.replace(distortion=(K1, K2))
        pts = jnp.array([[7.0, -3.0, 0.0], [-20.0, -26.0, 5.0], [-31.0, -22.0, -8.0]])
        for p in pts:
            for uv in (jnp.array([0.0, 0.0]), jnp.array([3.0, -2.0])):
                m_u = jnp.stack(cam.lattice.position_xy(*o.project(cam, p, uv)))
                m_d = jnp.stack(cam.lattice.position_xy(*o.project(dist, p, uv)))
                r = float(jnp.linalg.norm(m_u))
                # the chief ray meets the array radially displaced by (k1 r² + k2 r⁴)·m
                np.testing.assert_allclose(
                    m_d - m_u, m_u * (K1 * r**2 + K2 * r**4), rtol=1e-9, atol=1e-12
                )
                assert abs(float(jnp.linalg.norm(m_d)) - r) > 0.01 * (r / 15) ** 3  # not vacuous


@eqx.filter_jit
def _round_trip(cam, col, row, u):
    x0, y0, tx, ty, ok = pixel_ray_xy(cam, col, row, *u)
    return (x0, y0, tx, ty, ok), trace_xy(cam, x0, y0, tx, ty)


@settings(max_examples=6)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["rectangular", "hexagonal"]))
def test_pixel_ray_inverts_trace_with_distortion_and_jitter(seed, kind):
    rng = np.random.default_rng(seed)
    base = o.crop(o.imperx_b6620(kind), 8, 6, center=(150, 100))
    lat = base.lattice
    jit = 0.04 * float(lat.pitch) * rng.standard_normal((lat.n_t, lat.n_s, 2))
    cam = base.replace(
        distortion=(K1, K2),
        lattice=lat.replace(jitter=jit),
    )
    n = 256
    col = jnp.asarray(rng.uniform(0, cam.width_px - 1, n), jnp.float32)
    row = jnp.asarray(rng.uniform(0, cam.height_px - 1, n), jnp.float32)
    u = [jnp.asarray(rng.uniform(0, 1, n), jnp.float32) for _ in range(3)]
    (x0, y0, tx, ty, ok), (c2, r2, ok2) = _round_trip(cam, col, row, u)
    ok = np.asarray(ok)
    assert ok.mean() > 0.2 and np.array_equal(np.asarray(ok2)[ok], ok[ok])
    # float32 at 15 mm off axis: 1e-4 px round-off; 2e-3 px tolerance
    np.testing.assert_allclose(np.asarray(c2)[ok], np.asarray(col)[ok], atol=2e-3)
    np.testing.assert_allclose(np.asarray(r2)[ok], np.asarray(row)[ok], atol=2e-3)
    # the same world rays traced without the distortion land lenslets away: the check has teeth
    c3 = eqx.filter_jit(trace_xy)(base, x0, y0, tx, ty)[0]
    assert np.median(np.abs(np.asarray(c3) - np.asarray(col))[ok]) > 5.0


def test_distortion_gradients_match_finite_differences():
    with jax.enable_x64(True):
        cam = as_f64(off_axis())
        p, uv = jnp.array([-25.0, -20.0, 4.0]), jnp.array([2.0, -1.0])

        def proj(k):
            return o.project(cam.replace(distortion=k), p, uv)

        def back(k):  # through the Newton inverse of the distortion
            x0, y0, tx, ty, _ = pixel_ray_xy(cam.replace(distortion=k), 40.3, 30.7, 0.3, 0.6, 0.2)
            return jnp.stack([x0, y0, 1e3 * tx, 1e3 * ty])

        k = jnp.array([K1, K2])
        for f, scale in ((jax.jit(proj), 1e-6), (jax.jit(back), 1e-6)):
            jac = np.asarray(jax.jit(jax.jacfwd(f))(k))
            rev = np.asarray(jax.jit(jax.jacrev(f))(k))
            for i, h in enumerate((scale, scale * 1e-3)):
                e = np.zeros(2)
                e[i] = h
                fd = (np.asarray(f(k + e)) - np.asarray(f(k - e))) / (2 * h)
                # central differences in float64: relative error ~h² ≪ 1e-6
                np.testing.assert_allclose(jac[:, i], fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max())
                np.testing.assert_allclose(rev[:, i], jac[:, i], rtol=1e-9)
            assert np.abs(jac).min() > 0  # every output depends on k1 and k2


def test_changing_distortion_values_does_not_recompile():
    cam = off_axis(distortion=(K1, K2))

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def proj(c):
        return o.project(c, jnp.array([1.0, 2.0, 3.0]), jnp.array([1.0, 0.0]))

    a = proj(cam)
    b = proj(eqx.tree_at(lambda c: c.distortion, cam, jnp.array([2 * K1, 0.0])))
    assert not np.allclose(a, b)


def test_focused_point_lands_under_the_distorted_lenslet(key):
    cam = off_axis(distortion=(K1, K2))
    perfect = off_axis()
    m = np.asarray(perfect.lattice.position(3, 2))  # undistorted image of the point: lenslet (3, 2)
    pt = jnp.array([[m[0] / -0.5, m[1] / -0.5, 0.0]])  # in focus (z = 0): x = m / M
    r2 = float(m @ m)
    (s_d, t_d), _, _ = cam.lattice.nearest(jnp.asarray(m * (1 + K1 * r2 + K2 * r2**2)))
    assert (int(s_d), int(t_d)) != (3, 2)  # the prediction moves it ~3 lenslets
    for c, expect in ((cam, (int(s_d), int(t_d))), (perfect, (3, 2))):
        img = np.asarray(o.render_particles(c, pt, jnp.ones(1), key, rays_per_particle=512))
        lit = np.argwhere(img > 0)
        xs = np.asarray(c.pixel_to_sensor(jnp.asarray(lit[:, ::-1], jnp.float32))) / float(
            c.microimage_scale
        )
        idx = np.asarray(c.lattice.nearest(jnp.asarray(xs))[0])
        light = img[lit[:, 0], lit[:, 1]]
        # all rays pass the predicted lenslet; only the bilinear splat bleeds over the rim
        assert light[(idx == expect).all(axis=1)].sum() > 0.95 * light.sum() and light.sum() > 0.99


def _mean_cos4(m_xy, radius, s_i, n=400):
    """Quadrature of cos⁴θ over the aperture disc, rays from the aperture to MLA points m (mm)."""
    r = radius * np.sqrt((np.arange(n) + 0.5) / n)
    phi = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    ax, ay = (r[:, None] * np.cos(phi)).ravel(), (r[:, None] * np.sin(phi)).ravel()
    d2 = (m_xy[:, 0, None] - ax) ** 2 + (m_xy[:, 1, None] - ay) ** 2
    return float(np.mean(1.0 / (1.0 + d2 / s_i**2) ** 2))


def test_natural_vignetting_follows_cos4(key):
    ratios, expect, chief = [], [], []
    for center in ((0, 0), (160, 110)):
        cam = off_axis(center=center)
        on = white(cam.replace(natural_vignetting=True), key)
        off = white(cam, key)
        ratios.append(float(on.sum() / off.sum()))
        m = np.asarray(cam.lattice.centers()).reshape(-1, 2)
        expect.append(_mean_cos4(m, 0.5 * float(cam.aperture), float(cam.image_distance)))
        chief.append(
            float(np.mean(1 / (1 + np.sum(m**2, axis=1) / float(cam.image_distance) ** 2) ** 2))
        )
    # each image's mean weight equals the aperture quadrature (same rays on and off: only the
    # quasi-random weighting error of ~1.5e-5 rays remains)
    np.testing.assert_allclose(ratios, expect, atol=5e-4)
    # edge/centre ratio vs the textbook cos⁴ of the chief-ray angle (to O((D/2s_i)²·tan²θ) ≈ 3e-4)
    np.testing.assert_allclose(ratios[1] / ratios[0], chief[1] / chief[0], atol=1.5e-3)
    assert chief[1] < 0.975  # the off-axis crop is 7° off axis: a measurable fall-off


def test_particle_cos4_weight(key):
    cam = off_axis(natural_vignetting=True)
    m = np.asarray(cam.lattice.position(3, 2))
    pt = jnp.array([[m[0] / -0.5, m[1] / -0.5, 0.0]])
    total = float(o.render_particles(cam, pt, jnp.ones(1), key, rays_per_particle=2048).sum())
    # all rays of an in-focus point converge on m: the mean of cos⁴ over the aperture
    expect = _mean_cos4(m[None], 0.5 * float(cam.aperture), float(cam.image_distance))
    assert abs(total - expect) < 2e-4 and expect < 0.98


@pytest.mark.parametrize("kind", ["rectangular", "hexagonal"])
def test_lenslet_transmission_and_jitter_in_white_images(kind, key):
    base = o.crop(o.imperx_b6620(kind), 12, 10)
    lat = base.lattice
    t_idx, s_idx = np.indices((lat.n_t, lat.n_s))
    # lit lenslets two apart (≥ 1.7 pitch): each microimage sits alone, so a plain centroid is exact
    tr = ((t_idx % 2 == 0) & (s_idx % 2 == 0)).astype(float)
    tr[4, 4], tr[6, 6] = 0.4, 0.0  # one dim, one missing
    jit = 0.04 * float(lat.pitch) * np.random.default_rng(2).standard_normal((lat.n_t, lat.n_s, 2))
    cam = base.replace(lattice=lat.replace(jitter=jit, transmission=tr))
    img = np.asarray(white(cam, key))
    true, nominal = np.asarray(cam.microimage_centers()), np.asarray(base.microimage_centers())
    rows, cols = np.indices(img.shape)
    energy, meas, shift = {}, [], []
    for t in range(2, lat.n_t - 1, 2):  # interior: the jittered discs stay on the sensor
        for s in range(2, lat.n_s - 1, 2):
            c0 = nominal[t, s]
            near = img * (
                (cols - c0[0]) ** 2 + (rows - c0[1]) ** 2
                < (0.75 * float(cam.pixels_per_lenslet)) ** 2
            )
            energy[t, s] = near.sum()
            if tr[t, s] > 0:
                meas.append(
                    [
                        np.sum(near * cols) / near.sum() - c0[0],
                        np.sum(near * rows) / near.sum() - c0[1],
                    ]
                )
                shift.append(true[t, s] - c0)
    # decentred lenslets keep their cells (apertures) on the lattice: every full lenslet collects
    # the same light, a dim one 0.4 of it, a missing one none (16 rays per pixel: 0.5 % noise per
    # lenslet, up to 2.3 % measured on the dim one's ratio; 0.1 % at 256 rays)
    full = np.array([e for k, e in energy.items() if tr[k] == 1])
    assert full.std() / full.mean() < 0.015 and full.mean() > 20
    assert energy[6, 6] == 0.0
    np.testing.assert_allclose(energy[4, 4] / full.mean(), 0.4, rtol=0.035)
    meas, shift = np.array(meas), np.array(shift)
    assert np.abs(shift).max() > 0.5  # px: the jitter is visible (σ = 0.56 px)
    # each microimage moves with its lenslet's optical centre (× the microimage scale): slope 1 and
    # an RMS error of the 16-ray Monte-Carlo noise (measured 0.021 / 0.027 px rect / hex; 0.004 /
    # 0.005 px at 256 rays)
    assert abs(np.sum(meas * shift) / np.sum(shift**2) - 1) < 0.03
    assert np.sqrt(np.mean((meas - shift) ** 2)) < 0.045


def _speckle_image(cam, key, n, sampling):
    tex = synth.SpeckleTexture(0.6, 1.0, fill=0.6, background=0.1, seed=3)
    return np.asarray(
        o.render_surface(cam, synth.Plate(6.0, tex), key, samples_per_pixel=n, sampling=sampling)
    )


def test_sampling_patterns_render_the_same_mean_image():
    cam = o.crop(o.imperx_b6620(), 10, 8)
    # reference: 8 independent 16-ray quasi renders averaged (128 rays per pixel, no new compile)
    ref = np.mean(
        [_speckle_image(cam, jax.random.key(100 + i), 16, "quasi") for i in range(8)], axis=0
    )
    errs = {}
    for sampling in ("quasi", "random", "grid"):
        a = _speckle_image(cam, jax.random.key(1), 16, sampling)
        b = _speckle_image(cam, jax.random.key(2), 16, sampling)
        # two independent renders: their difference estimates the per-pixel MC noise
        sigma = np.std(a - b) / np.sqrt(2)
        assert abs(a.mean() - ref.mean()) < 5 * sigma / np.sqrt(a.size) + 1e-4, sampling  # unbiased
        errs[sampling] = np.sqrt(np.mean((a - ref) ** 2))
        assert 0.5 * sigma < errs[sampling] < 2.0 * sigma + 0.02  # the error is the MC noise
    assert errs["random"] > 1.2 * max(errs["quasi"], errs["grid"])  # stratification pays
    assert not np.array_equal(
        _speckle_image(cam, jax.random.key(1), 16, "random"),
        _speckle_image(cam, jax.random.key(1), 16, "quasi"),
    )
    with pytest.raises(ValueError, match="square samples_per_pixel"):
        _speckle_image(cam, jax.random.key(1), 12, "grid")
    with pytest.raises(ValueError, match="sampling must be one of"):
        _speckle_image(cam, jax.random.key(1), 16, "sobol")


def test_camera_file_keys_for_distortion_and_vignetting():
    cam = o.crop(o.imperx_b6620(), 10, 8)
    assert "distortion_k1" not in camera_to_dict(cam)["main_lens"]  # a lab's file has no such key
    d = camera_to_dict(cam.replace(distortion=(K1, K2), natural_vignetting=True))
    assert (
        d["main_lens"]["distortion_k1"] == pytest.approx(K1)
        and d["main_lens"]["natural_vignetting"]
    )
    back = camera_from_dict(d)
    np.testing.assert_allclose(back.distortion, [K1, K2], rtol=1e-6)
    assert back.natural_vignetting and camera_from_dict(camera_to_dict(cam)).distortion is None
    with pytest.raises(ValueError, match=r"main_lens\.distortion_k1"):
        camera_from_dict({**d, "main_lens": {**d["main_lens"], "distortion_k1": "big"}}, "cam.toml")
