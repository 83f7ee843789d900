"""Synthetic scenes: textures, surfaces, vortex ring, motions, the data-set writer and its CLI."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tifffile
import xarray as xr
from hypothesis import given
from hypothesis import strategies as st

from lffsi_jax import optics as o
from lffsi_jax import synth
from lffsi_jax.cli.main import main as cli_main
from lffsi_jax.io.camera_file import load_camera
from lffsi_jax.synth._config import SynthConfig, load_synth_config
from lffsi_jax.synth._dataset import write_dataset


def test_dot_grid_texture_values():
    tex = synth.DotGridTexture(1.0, 0.45, background=0.05, foreground=1.0, edge=0.005)
    on = tex(jnp.array([[0.0, 0.0], [3.0, -2.0], [0.1, 0.1]]))
    off = tex(jnp.array([[0.5, 0.5], [0.3, 0.0]]))
    np.testing.assert_allclose(on, 1.0, atol=1e-4)
    np.testing.assert_allclose(off, 0.05, atol=1e-4)


def test_speckle_covers_the_expected_fraction(rng):
    tex = synth.SpeckleTexture(
        0.8, 1.2, fill=0.6, background=0.0, foreground=1.0, edge=0.005, seed=4
    )
    pts = jnp.asarray(rng.uniform(-40, 40, (200000, 2)), jnp.float32)
    cover = float(jnp.mean(tex(pts) > 0.5))
    # expected coverage of independent dots (one per cell of 1.5 mm), overlaps small:
    #   fill·E[πd²/4]/cell²
    mean_area = np.pi / 4 * (1.2**3 - 0.8**3) / (3 * 0.4)
    expect = 1 - np.exp(-0.6 * mean_area / 1.5**2)
    assert abs(cover - expect) < 0.04


@given(st.floats(-30, 30), st.floats(-40, 40), st.floats(-0.05, 0.05), st.floats(-0.05, 0.05))
def test_plate_intersection_is_analytic(z0, tilt, tx, ty):
    plate = synth.Plate(z0, synth.UniformTexture(), tilt_deg=tilt)
    ray = jnp.array([1.0, -2.0, tx, ty])
    z, hit = plate.intersect(ray)
    s = np.tan(np.radians(tilt))
    expect = (z0 + 1.0 * s) / (1 - tx * s)  # z = z0 + x(z)·tanα with x(z) = 1 + tx·z
    assert bool(hit)
    np.testing.assert_allclose(z, expect, rtol=1e-4, atol=1e-4)


def test_flag_intersection_satisfies_height(rng):
    flag = synth.Flag(
        8.0,
        synth.UniformTexture(),
        x_le=-5,
        length=10,
        width=6,
        amplitude=2.5,
        wavelength=12,
        time=0.013,
    )
    for x0 in rng.uniform(-4.9, 4.9, 10):
        ray = jnp.array([x0, 0.5, 0.04, -0.02])
        z, hit = flag.intersect(ray)
        xy = ray[:2] + ray[2:] * z
        np.testing.assert_allclose(z, flag.height(xy), atol=1e-4)
        assert bool(hit)


def test_vortex_ring_velocity():
    ring = synth.VortexRing(
        center=(1.0, 2.0, 3.0), axis=(0, 0, 1), radius=6.0, core=1.5, circulation=10.0
    )
    c = jnp.array([1.0, 2.0, 3.0])
    v = ring.velocity(c)
    # at the centre u_a = (1/ρ)∂(ρφ)/∂ρ → 2φ'(0) = 2Γ/(πR)·(1 − e^(−R²/σ²))
    np.testing.assert_allclose(
        v, [0, 0, 2 * 10 / (np.pi * 6) * (1 - np.exp(-16))], rtol=1e-4, atol=1e-6
    )
    # on the axis the flow is purely axial (no radial component, smooth across the axis)
    on_axis = np.asarray(
        ring.velocity(jnp.array([[1.0, 2.0, 5.0], [1.0 + 1e-3, 2.0, 5.0], [1.0 - 1e-3, 2.0, 5.0]]))
    )
    np.testing.assert_allclose(on_axis[0, :2], 0.0, atol=1e-6)
    np.testing.assert_allclose(on_axis[1], on_axis[2] * np.array([-1, 1, 1]), atol=1e-5)
    # circulation on a circle of radius a around the core: Γ(1 − e^(−a²/σ²))
    a, n = 1.0, 400
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = np.column_stack([1 + 6 + a * np.cos(phi), np.full(n, 2.0), 3 + a * np.sin(phi)])
    tang = np.column_stack([-np.sin(phi), np.zeros(n), np.cos(phi)])
    circ = (
        np.sum(np.asarray(ring.velocity(jnp.asarray(pts, jnp.float32))) * tang) * 2 * np.pi * a / n
    )
    # the Gaussian core's circulation Γ(1 − e^(−a²/σ²)), up to the axisymmetric (ring-curvature)
    # correction of order a/R = 1/6 (measured 6.6 %)
    np.testing.assert_allclose(abs(circ), 10 * (1 - np.exp(-(a**2) / 1.5**2)), rtol=0.1)


def test_vortex_ring_is_divergence_free(rng):
    with jax.enable_x64(True):
        ring = synth.VortexRing(
            center=(0.5, -1.0, 2.0), axis=(0.0, 0.6, 0.8), radius=6.0, core=1.5, circulation=10.0
        )
        for q in rng.uniform(-8, 10, (12, 3)):
            jac = np.asarray(jax.jacfwd(ring.velocity)(jnp.asarray(q)))
            assert abs(np.trace(jac)) < 1e-10 * max(np.linalg.norm(jac), 1e-3)


class _Rotation:
    """Rigid rotation about z at ω rad/frame: the exact solution is a rotation matrix."""

    def velocity(self, p):
        return jnp.stack([-0.2 * p[..., 1], 0.2 * p[..., 0], jnp.zeros_like(p[..., 0])], axis=-1)


def test_advect_rk4_matches_exact_rotation():
    p0 = jnp.array([[1.0, 0.0, 0.5], [0.0, 2.0, -1.0]])
    p1 = synth.advect(_Rotation(), p0, dt=1.0, substeps=4)
    c, s = np.cos(0.2), np.sin(0.2)
    exact = np.column_stack([c * p0[:, 0] - s * p0[:, 1], s * p0[:, 0] + c * p0[:, 1], p0[:, 2]])
    np.testing.assert_allclose(p1, exact, atol=1e-6)


def test_trapezoidal_profile_limits():
    period = synth.trapezoidal_period(5.0, 17.0, 10.0, 35.0)
    t = np.linspace(0, 2 * period, 8001)
    with jax.enable_x64(True):  # second differences need float64
        z = np.asarray(synth.trapezoidal(jnp.asarray(t), 5.0, 17.0, 10.0, 35.0))
    dt = t[1] - t[0]
    v = np.gradient(z, dt)
    a = np.gradient(v, dt)
    np.testing.assert_allclose([z.min(), z.max()], [5.0, 17.0], atol=1e-3)
    np.testing.assert_allclose(np.abs(v).max(), 10.0, rtol=1e-3)
    assert np.percentile(np.abs(a), 99) < 35.0 * 1.05
    np.testing.assert_allclose(
        period, 2 * (12.0 / 10.0 + 10.0 / 35.0), rtol=1e-9
    )  # stroke/v + v/a, out and back


def test_sinusoidal_motion():
    t = np.linspace(0, 0.08, 9)
    z = np.asarray(synth.sinusoidal(t, 12.0, 18.0, 12.5))
    np.testing.assert_allclose(z[[0, 4, 8]], [12.0, 18.0, 12.0], atol=1e-5)


def test_particles_behind_the_surface_are_hidden():
    plate = synth.Plate(10.0, synth.UniformTexture())
    vis = synth.visible_particles(plate, jnp.array([[0, 0, 5.0], [0, 0, 12.0]]))
    np.testing.assert_array_equal(vis, [1.0, 0.0])


def tiny_config(**over):
    cfg = SynthConfig.model_validate(
        {
            "camera": {"crop": [16, 12]},
            "sequence": {"n_frames": 3},
            "particles": {
                "density_ppm": 0.5,
                "volume_mm": [[-1.2, 1.2], [-0.9, 0.9], [-5, 5]],
                "rays": 16,
            },
            "flow": {"radius_mm": 0.8, "core_mm": 0.3, "circulation_mm2": 0.3},
            "surface": {"samples_per_pixel": 2, "frequency_hz": 25.0},
            "target": {"depths_mm": [-10.0, 10.0], "samples_per_pixel": 2},
            **over,
        }
    )
    return cfg


def test_write_dataset(tmp_path):
    cfg = tiny_config()
    out = write_dataset(cfg, tmp_path / "ds", progress=False)
    frames = sorted((out / "frames").glob("*.tif"))
    assert len(frames) == 3
    raw = tifffile.imread(frames[0])
    assert raw.dtype == np.uint16 and raw.max() < 4096 and raw.max() > 100
    cam = load_camera(out / "camera.toml")
    assert (cam.width_px, cam.height_px) == raw.shape[::-1]
    ds = xr.open_dataset(out / "truth" / "truth.nc")
    assert ds.particle_position.shape == (3, round(0.5 * 16 * 12), 3)
    np.testing.assert_allclose(
        ds.surface_depth.values, synth.sinusoidal(np.arange(3) / 100.0, 12.0, 18.0, 25.0), atol=1e-5
    )
    # frames are particles + surface + noise: the noise-free components add up to the frame
    p = tifffile.imread(out / "truth/particles/frame_00000.tif")
    s = tifffile.imread(out / "truth/surface/frame_00000.tif")
    resid = raw.astype(float) - (p + s + cfg.sensor.dark_offset_counts)
    assert abs(resid.mean()) < 1.0 and resid.std() < 3 * np.sqrt(2000 + 4)
    # particles advect by the analytic field between frames
    ring = synth.VortexRing(radius=0.8, core=0.3, circulation=0.3)
    p0, p1 = ds.particle_position.values[0], ds.particle_position.values[1]
    moved = np.asarray(synth.advect(ring, jnp.asarray(p0)))
    box = np.asarray(cfg.particles.volume_mm)
    stayed = np.all((moved >= box[:, 0]) & (moved <= box[:, 1]), axis=1)
    assert 0 < stayed.sum() < stayed.size  # some left the box and were replaced by new ones
    np.testing.assert_allclose(p1[stayed], moved[stayed], atol=1e-5)
    assert np.all((p1 >= box[:, 0]) & (p1 <= box[:, 1]))
    targets = (out / "target.toml").read_text()
    assert 'file = "calib/z-10.000.tif"' in targets and "z_mm = 10.0" in targets
    ds.close()


def test_bad_config_names_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[surface]\nkind = "plate"\nz_mn_mm = 3\n')
    with pytest.raises(ValueError, match=r"bad\.toml: surface\.z_mn_mm: unknown key"):
        load_synth_config(bad)
    bad.write_text("[particles]\ndensity_ppm = -1\n")
    with pytest.raises(ValueError, match=r"particles\.density_ppm"):
        load_synth_config(bad)
    assert cli_main(["synth", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "x")]) == 1


def test_every_command_has_help(capsys):
    from lffsi_jax.cli.main import COMMANDS, build_parser

    parser = build_parser()
    for name in COMMANDS:
        with pytest.raises(SystemExit) as done:
            parser.parse_args([name, "--help"])
        assert done.value.code == 0
        out = capsys.readouterr().out
        assert out.startswith(f"usage: lffsi {name}") and len(out) > 200, name
    # the installed entry point runs
    res = subprocess.run(
        [sys.executable, "-m", "lffsi_jax.cli.main", "--help"], capture_output=True, text=True
    )
    assert res.returncode == 0 and "synth" in res.stdout


def test_small_scene_renders_quickly(key):
    cam = o.crop(o.imperx_b6620(), 20, 16)
    tex = synth.SpeckleTexture(5 * 0.154, 9 * 0.154)
    p_img, s_img = synth.render_components(
        cam,
        key,
        particles=jnp.array([[0.0, 0.0, 3.0]]),
        surface=synth.Plate(10.0, tex),
        samples_per_pixel=2,
        rays_per_particle=32,
    )
    assert float(p_img.sum()) == pytest.approx(20000.0, rel=1e-4)
    assert 0.05 * 2000 < float(s_img.mean()) < 2000
    jax.block_until_ready(s_img)


def test_static_fraction_holds_the_first_particles_still():
    """``particles.static_fraction``: the first round(f·n) particles keep their seeded positions;
    the others follow exactly the trajectories of the default (f = 0) set."""
    import jax

    from lffsi_jax.synth._dataset import particle_tracks

    base = tiny_config()
    cam = synth.build_camera(base)
    key = jax.random.key(0)
    moving = particle_tracks(base, cam, key)
    cfg = tiny_config(particles={**base.particles.model_dump(), "static_fraction": 0.5})
    tracks = particle_tracks(cfg, cam, key)
    m = round(0.5 * moving.shape[1])
    np.testing.assert_array_equal(
        tracks[:, :m], np.broadcast_to(moving[:1, :m], tracks[:, :m].shape)
    )
    np.testing.assert_array_equal(tracks[:, m:], moving[:, m:])
    assert np.abs(moving[1:, :m] - moving[:1, :m]).max() > 1e-3  # they would have moved


def test_inflow_boundary_keeps_the_seeding_uniform():
    """``particles.boundary = "inflow"``: particles leaving a box cut through a vortex ring are
    replaced by ones entering through its inflow faces, so after 120 frames the 27 cells of the
    box still hold equal shares (chi²/dof near 1); periodic wrapping (the previous behaviour)
    lets the ring's closed orbits collect particles (chi²/dof ≈ 100), and fails the same bar."""
    import jax

    ring = synth.VortexRing((0.0, -8.0, 0.0), (1.0, 0.0, 0.0), 8.0, 2.5, 20.0)
    box = ((-2.6, 2.6), (-2.0, 2.0), (-6.5, 6.5))
    n = 1500
    p0 = synth.random_particles(jax.random.key(0), n, box)
    edges = [np.linspace(lo, hi, 4) for lo, hi in box]

    def chi2(boundary):
        def step(q, k):
            a = synth.advect(ring, q)
            if boundary == "wrap":
                return synth.wrap_into(a, box), None
            return synth.enter_through_inflow(ring, a, box, k), None

        q, _ = jax.lax.scan(step, p0, jax.random.split(jax.random.key(1), 120))
        h, _ = np.histogramdd(np.asarray(q), bins=edges)
        e = n / h.size
        return float(((h - e) ** 2 / e).sum() / (h.size - 1))

    assert chi2("inflow") < 2.0
    assert chi2("wrap") > 10.0
