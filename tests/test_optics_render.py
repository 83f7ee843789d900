"""Rendering: energy conservation, translation equivariance, gradients vs finite differences."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax import optics as o
from lffsi_jax import synth


@given(
    st.integers(0, 2**31 - 1), st.sampled_from([16, 64]), st.sampled_from(["bilinear", "gaussian"])
)
def test_splat_conserves_energy(seed, n, kind):
    rng = np.random.default_rng(seed)
    px = jnp.asarray(
        rng.uniform(2, 37, (n, 2)), jnp.float32
    )  # inside a 40×40 image, off the border
    val = jnp.asarray(rng.uniform(0, 1, n), jnp.float32)
    img = o.splat(jnp.zeros((40, 40)), px, val, kind)
    np.testing.assert_allclose(float(img.sum()), float(val.sum()), rtol=1e-5)
    # centroid of each deposit is the deposit position
    # (exact for bilinear; Gaussian truncated at 3×3 is close)
    one = o.splat(jnp.zeros((40, 40)), px[:1], jnp.ones(1), kind)
    rows, cols = np.indices((40, 40))
    c = np.array([(one * cols).sum(), (one * rows).sum()])
    np.testing.assert_allclose(c, np.asarray(px[0]), atol=1e-4 if kind == "bilinear" else 0.05)


def integer_pitch_camera():
    """A camera whose microimage pitch is exactly 14 sensor pixels, so shifts by whole lenslets
    are whole-pixel image shifts."""
    base = o.crop(o.imperx_b6620(), 24, 20)
    pp = float(base.lattice.pitch * base.microimage_scale) / 14.0
    return o.Camera(85.0, -0.5, base.lattice, 0.308, pp, 24 * 14, 20 * 14)


@settings(max_examples=6)
@given(
    st.integers(0, 2**31 - 1),
    st.sampled_from([-9.0, 6.0]),
    st.sampled_from([(1, 0), (0, 2), (2, 1)]),
)
def test_translated_scene_renders_translated(seed, z, shift):
    # moving an object at depth z by Δ = −k·p·S_o(z)/s_i moves its light field by k lenslets, which
    # is exactly k·14 pixels on the sensor (same aperture samples: same key and particle order)
    cam = integer_pitch_camera()
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-0.4, 0.4, 5), rng.uniform(-0.4, 0.4, 5), np.full(5, z)])
    k = np.asarray(shift, float)
    delta = -k * float(cam.lattice.pitch) * float(cam.reduced_depth(z)) / float(cam.image_distance)
    key = jax.random.key(seed)
    a = np.asarray(
        o.render_particles(
            cam, jnp.asarray(pts, jnp.float32), jnp.ones(5), key, rays_per_particle=256
        )
    )
    moved = pts + np.array([delta[0], delta[1], 0.0])
    b = np.asarray(
        o.render_particles(
            cam, jnp.asarray(moved, jnp.float32), jnp.ones(5), key, rays_per_particle=256
        )
    )
    dx, dy = int(shift[0] * 14), int(shift[1] * 14)
    np.testing.assert_allclose(b[dy:, dx:], a[: a.shape[0] - dy, : a.shape[1] - dx], atol=2e-5)
    assert a.sum() > 0.9 * 5  # the scene is inside the field, so the comparison is not vacuous


def test_particle_image_gradients_match_finite_differences(key):
    with jax.enable_x64(True):
        cam = jax.tree.map(
            lambda x: x.astype(jnp.float64) if eqx.is_inexact_array(x) else x,
            o.crop(o.imperx_b6620(), 12, 10),
        )
        pts = jnp.array([[0.05, -0.1, 6.0], [-0.2, 0.1, -8.0]], jnp.float64)
        weights = jax.random.uniform(key, (cam.height_px, cam.width_px), jnp.float64)

        def loss(p, c):
            img = o.render_particles(
                c,
                p,
                jnp.ones(2, jnp.float64),
                key,
                rays_per_particle=24,
                kernel="gaussian",
                kernel_sigma_px=0.7,
            )
            return jnp.sum(img * weights)

        g = jax.grad(loss)(pts, cam)
        eps = 1e-6
        for i in range(2):
            for j in range(3):
                e = jnp.zeros_like(pts).at[i, j].set(eps)
                fd = (loss(pts + e, cam) - loss(pts - e, cam)) / (2 * eps)
                np.testing.assert_allclose(g[i, j], fd, rtol=1e-4, atol=1e-7)
        # camera parameters: main focal length and magnification
        gc = jax.grad(loss, argnums=1)(pts, cam)
        for name in ("main_focal", "magnification"):
            get = lambda c, name=name: getattr(c, name)  # noqa: E731
            plus = eqx.tree_at(get, cam, get(cam) + eps)
            minus = eqx.tree_at(get, cam, get(cam) - eps)
            fd = (loss(pts, plus) - loss(pts, minus)) / (2 * eps)
            assert np.isfinite(float(get(gc)))
            np.testing.assert_allclose(get(gc), fd, rtol=1e-3, atol=1e-6)


def test_surface_image_gradient_matches_finite_differences(key):
    with jax.enable_x64(True):
        cam = jax.tree.map(
            lambda x: x.astype(jnp.float64) if eqx.is_inexact_array(x) else x,
            o.crop(o.imperx_b6620(), 6, 4),
        )
        tex = synth.SpeckleTexture(0.6, 1.0, seed=3, edge=0.1)

        def loss(z0):
            plate = synth.Plate(z0, tex, tilt_deg=10.0)
            return jnp.mean(o.render_surface(cam, plate, key, samples_per_pixel=4) ** 2)

        g = jax.grad(loss)(jnp.float64(5.0))
        fd = (loss(5.0 + 1e-5) - loss(5.0 - 1e-5)) / 2e-5
        assert abs(float(g)) > 1e-6
        np.testing.assert_allclose(g, fd, rtol=1e-4)


def test_white_image_shows_vignetting_with_a_stop(key):
    cam = o.crop(o.imperx_b6620(), 30, 20)
    white = o.render_surface(
        cam, synth.Plate(0.0, synth.UniformTexture()), key, samples_per_pixel=8
    )
    mc = np.rint(np.asarray(cam.microimage_centers())).astype(int)
    centre_vals = np.asarray(white)[mc[..., 1], mc[..., 0]]
    np.testing.assert_allclose(centre_vals, 1.0, atol=1e-6)  # unvignetted: every ray passes
    stopped = eqx.tree_at(
        lambda c: (c.stop_distance, c.stop_diameter), cam, (jnp.asarray(60.0), jnp.asarray(16.5))
    )
    w2 = np.asarray(
        o.render_surface(
            stopped, synth.Plate(0.0, synth.UniformTexture()), key, samples_per_pixel=8
        )
    )
    # the extra stop clips the outer perspectives of the outer lenslets only
    assert w2.sum() < 0.97 * np.asarray(white).sum()
    np.testing.assert_allclose(w2[mc[10, 15, 1], mc[10, 15, 0]], 1.0, atol=1e-6)


def test_surface_render_matches_independent_numpy_trace():
    # same sample pattern in every pixel (jitter off) → the NumPy closed-form backward trace of
    # benchmarks/numpy_trace.py must give the same image up to float32 rounding
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from numpy_trace import render_plate_numpy

    cam = o.crop(o.imperx_b6620(), 16, 12)
    tex = synth.DotGridTexture(1.0, 0.45, edge=0.01)
    ours = np.asarray(
        o.render_surface(
            cam,
            synth.Plate(8.0, tex, tilt_deg=20.0),
            jax.random.key(0),
            samples_per_pixel=8,
            jitter=False,
        )
    )

    def np_tex(xi, eta):
        d = np.sqrt((xi - np.rint(xi)) ** 2 + (eta - np.rint(eta)) ** 2 + 1e-12)
        return 0.05 + 0.95 / (1 + np.exp(-(0.225 - d) / 0.01))

    ref = render_plate_numpy(
        np.asarray(o.quasi_random(8, 5)),
        F=85.0,
        M=-0.5,
        D=float(cam.aperture),
        pitch=0.077,
        f_ml=0.308,
        pixel=0.0055,
        width=cam.width_px,
        height=cam.height_px,
        n_s=16,
        n_t=12,
        z0=8.0,
        tilt=np.radians(20.0),
        texture=np_tex,
        offset=np.asarray(cam.lattice.offset),
        sensor_offset=np.asarray(cam.sensor_offset),
    )
    # a sample within float error of a lenslet or aperture edge can flip: compare robustly
    diff = np.abs(ours - ref)
    assert np.mean(diff < 1e-3) > 0.995
    assert ref.std() > 0.1  # the texture is resolved, so agreement is not trivial


def test_render_does_not_recompile_for_new_values(key):
    cam = o.crop(o.imperx_b6620(), 8, 6)
    pts = jnp.zeros((3, 3))

    @eqx.debug.assert_max_traces(max_traces=1)
    def render(c, p):
        return o.render_particles(c, p, jnp.ones(3), key, rays_per_particle=8)

    f = eqx.filter_jit(render)
    f(cam, pts)
    f(
        eqx.tree_at(lambda c: c.main_focal, cam, jnp.asarray(86.0, jnp.float32)), pts + 1.0
    )  # new values, same shapes
