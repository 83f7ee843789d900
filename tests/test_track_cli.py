"""``lffsi track`` and its driver on a tiny rendered case, with a stand-in for the one-frame
particle fit (a perfect locator: the true particles of the frame) so that the linking,
binning and files are checked against the truth; clear errors for bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lffsi_jax.cli.main import main
from lffsi_jax.flow import RayProjector, particle_views
from lffsi_jax.io.camera_file import save_camera
from lffsi_jax.optics import crop, imperx_b6620

CAM = crop(imperx_b6620(), 32, 32)
U = np.array([-4.0, 0.0, 4.0], np.float32)
UV = np.stack(np.meshgrid(U, U, indexing="xy"), -1).reshape(-1, 2)
SHIFT = np.array([0.15, -0.1, 0.05])  # mm/frame
F = 5


def _Fit(xyz):
    """A ``ParticleFit`` at ``xyz`` (JAX arrays, as the fit returns): valid, 1 µm 1σ."""
    from lffsi_jax.track import ParticleFit

    n = len(xyz)
    one = jnp.ones(n, jnp.float32)
    cov = jnp.broadcast_to(1e-6 * jnp.eye(3), (n, 3, 3))
    sup = jnp.full(n, len(UV), jnp.int32)
    return ParticleFit(jnp.asarray(xyz, jnp.float32), one, 0.7 * one, cov, 0 * one, sup, one > 0)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    d = tmp_path_factory.mktemp("track")
    save_camera(CAM, d / "camera.toml")
    box = jnp.array([[-1.5, 1.0], [-1.0, 1.5], [-0.8, 0.6]])
    p0 = (
        box[None, :, 0]
        + jax.random.uniform(jax.random.key(5), (40, 3)) * (box[:, 1] - box[:, 0])[None]
    )
    truth = np.asarray(p0, float)[:, None] + np.arange(F)[None, :, None] * SHIFT
    views = np.stack(
        [
            np.asarray(particle_views(RayProjector(CAM), UV, (32, 32), jnp.asarray(truth[:, t])))
            for t in range(F)
        ]
    )
    np.save(d / "views.npy", views)
    return d, truth, views


@pytest.fixture
def perfect_fit(case, monkeypatch):
    """FIT's API replaced by the truth: detection marks "the frame's particles" (a row far away),
    which the fit turns into the frame's true particles; refine moves each other start to the
    nearest true particle (``calls``: refinements of known particles)."""
    import lffsi_jax.track._shake as shake

    _, truth, views = case
    calls = {"refine": 0}

    def frame_of(v):
        return int(np.argmin([np.abs(v - w).max() for w in views]))

    def detect(volume, grid, settings):
        assert volume.shape == grid.shape  # the MART volume
        return np.full((1, 3), 1e6, np.float32)

    def refine(v, uv, projector, xyz0, settings, *, intensity0=None, resample=1):
        p = truth[:, frame_of(v)]
        start = np.asarray(xyz0, float)
        known = start[np.all(np.abs(start) < 1e5, axis=1)]
        calls["refine"] += len(known) == len(start)
        near = p[np.argmin(np.linalg.norm(known[:, None] - p[None], axis=-1), 1)]
        return _Fit(np.concatenate([near, p]) if len(known) < len(start) else near)

    monkeypatch.setattr(shake, "detect_particles", detect)
    monkeypatch.setattr(shake, "refine_particles", refine)
    return calls


ARGS = ["--volume", "-1.6", "1.6", "-1.6", "1.6", "-1.2", "1.2", "--voxel", "0.1"]
ARGS += ["--windows", "16", "--overlaps", "8", "--iterations", "2", "--quiet"]


def test_cli_track_tiny_case(case, perfect_fit, capsys):
    import pyvista as pv

    from lffsi_jax.io.tracks import read_tracks

    d, truth, _ = case
    out = d / "out"
    argv = ["track", str(d / "views.npy"), "--camera", str(d / "camera.toml"), "--out", str(out)]
    rc = main([*argv, *ARGS])
    assert rc == 0, capsys.readouterr().err
    assert "wrote 40 tracks" in capsys.readouterr().out
    assert perfect_fit["refine"] == F - 2  # established tracks are refined from frame 2 on
    tracks, bins = read_tracks(out / "tracks.nc")
    assert tracks.n_tracks == len(truth) and np.all(tracks.lengths() == F)
    first = tracks.position[:, 0]
    who = np.argmin(np.linalg.norm(first[:, None] - truth[None, :, 0], axis=-1), 1)
    np.testing.assert_allclose(tracks.position, truth[who], atol=1e-5)  # float32 on disk
    filled = bins.count > 0
    assert filled.sum() > 0 and bins.count.sum() <= len(truth) * (F - 1)
    want = np.broadcast_to(SHIFT, (filled.sum(), 3))
    np.testing.assert_allclose(bins.velocity[filled], want, atol=1e-5)  # float32 positions
    assert pv.read(out / "tracks.vtp").n_lines == len(truth)


def test_cli_track_help_and_bad_inputs(case, perfect_fit, capsys, tmp_path):
    with pytest.raises(SystemExit) as ex:
        main(["track", "--help"])
    assert ex.value.code == 0 and "tracks.nc" in capsys.readouterr().out
    d, _, views = case
    cam = ["--camera", str(d / "camera.toml"), "--out", str(tmp_path / "o")]
    assert main(["track", str(tmp_path / "missing.npy"), *cam, *ARGS]) == 1
    assert "no such file" in capsys.readouterr().err
    assert main(["track", str(d / "views.npy"), *cam, *ARGS, "--search-radius", "-1"]) == 1
    assert "--search-radius must be > 0" in capsys.readouterr().err
    np.save(tmp_path / "one.npy", views[:1])
    assert main(["track", str(tmp_path / "one.npy"), *cam, *ARGS]) == 1
    assert "at least two frames" in capsys.readouterr().err


def test_run_config_tracking_section(tmp_path):
    from lffsi_jax.pipeline._config import load_run_config, track_settings

    cfg, _, _ = load_run_config()
    assert cfg.tracking.enabled is False  # off by default until the accuracy holds
    (tmp_path / "on.toml").write_text("[tracking]\nenabled = true\nsearch_radius_mm = 0.2\n")
    cfg, _, _ = load_run_config(tmp_path / "on.toml")
    assert cfg.tracking.enabled and track_settings(cfg).search_radius_mm == 0.2
    for bad, word in (("search_radius_mm = -1", "search_radius_mm"), ("radius = 0", "radius")):
        (tmp_path / "bad.toml").write_text(f"[tracking]\n{bad}\n")
        with pytest.raises(ValueError, match=word) as err:
            load_run_config(tmp_path / "bad.toml")
        assert "bad.toml" in str(err.value) and "tracking" in str(err.value)


def test_driver_with_a_flow_predictor_bins_on_its_grid(case, perfect_fit):
    from lffsi_jax.flow import VectorField
    from lffsi_jax.track import TrackSettings, reconstruct_tracks

    _, truth, views = case
    x, y, z = np.linspace(-1.2, 1.2, 4), np.linspace(-1.2, 1.2, 4), np.linspace(-0.8, 0.8, 3)
    shape = (3, 4, 4)
    field = VectorField(
        x, y, z, np.broadcast_to(SHIFT, (*shape, 3)), np.ones(shape), np.ones(shape, bool)
    )
    s = _settings(link=TrackSettings(init_radius_mm=0.05))  # only a good predictor links frame 1
    res = reconstruct_tracks(list(views), F, UV, CAM, s, flow=field)
    assert res.tracks.n_tracks == len(truth) and np.all(res.tracks.lengths() == F)
    np.testing.assert_allclose(res.bins.x, x)
    filled = res.bins.count > 0
    want = np.broadcast_to(SHIFT, (filled.sum(), 3))
    np.testing.assert_allclose(res.bins.velocity[filled], want, atol=1e-5)  # float32 fits
    assert res.bins.guided == "uv"  # the flow guides u and v to the bin centres
    assert res.statistics["unmatched_fraction"] == 0 and len(res.positions) == F


def test_run_config_locate_keys_reach_the_fit(tmp_path):
    from lffsi_jax.pipeline._config import load_run_config, locate_settings, track_settings
    from lffsi_jax.track import tracking_settings

    cfg, _, _ = load_run_config()
    s = locate_settings(cfg)
    assert s.pixel_area and s.covariance == "views"  # raw views: each view pixel is a lenslet
    same = tracking_settings(CAM, volume_mm=(-1, 1, -1, 1, -1, 1), voxel_mm=0.1).locate
    assert same.pixel_area and float(same.sigma_px) == float(s.sigma_px)  # lffsi track: as run
    # raw views start from the depth search, as lffsi run's default
    assert s.search_samples == same.search_samples > 0
    assert float(s.search_mm) == float(same.search_mm) == 3.0
    assert not _settings().locate.pixel_area  # given (point-sampled) views
    text = "[tracking]\nsigma_px = 0.5\nradius = 2\nsweeps = 3\npixel_area = false\n"
    text += "search_samples = 0\nsearch_mm = 1.5\ncluster = 3\ncluster_px = 4.5\n"
    text += "outlier_sigma = 3.5\n"
    assert s.cluster == 1 and track_settings(cfg).outlier_sigma == 0  # off by default
    (tmp_path / "on.toml").write_text(text)
    cfg, _, _ = load_run_config(tmp_path / "on.toml")
    s = locate_settings(cfg)
    assert float(s.sigma_px) == 0.5 and s.radius == 2 and int(s.sweeps) == 3
    assert not s.pixel_area and s.search_samples == 0 and float(s.search_mm) == 1.5
    assert s.cluster == 3 and float(s.cluster_px) == 4.5
    assert track_settings(cfg).outlier_sigma == 3.5
    bads = ("sigma_px = 0", "threshold = 1.5", "min_views = -1", "covariance = 'x'")
    for bad in (*bads, "search_mm = 0", "search_samples = -1", "cluster = 0", "cluster_px = -1"):
        (tmp_path / "bad.toml").write_text(f"[tracking]\n{bad}\n")
        with pytest.raises(ValueError, match=bad.split()[0]):
            load_run_config(tmp_path / "bad.toml")


def _settings(**kw):
    from lffsi_jax.track import tracking_settings

    return tracking_settings(
        CAM,
        raw=False,
        n_views=len(UV),
        volume_mm=(-1.6, 1.6, -1.6, 1.6, -1.2, 1.2),
        voxel_mm=0.1,
        iterations=2,
        windows=(16,),
        overlaps=(8,),
        **kw,
    )


def test_driver_uses_given_volumes(case, perfect_fit, monkeypatch):
    """With ``volumes_of`` (a run's stored MART volumes) no frame's volume is reconstructed
    (``shake = False``: with it, the residual views' volumes are); a volume on another grid is
    refused naming the frame."""
    import lffsi_jax.track._driver as driver
    from lffsi_jax.track import reconstruct_tracks

    _, truth, views = case
    s = _settings(shake=False)
    shape = s.flow.grid().shape
    seen = []

    def no_mart(*a, **k):
        raise AssertionError("reconstruct_volume called although volumes were given")

    monkeypatch.setattr(driver, "reconstruct_volume", no_mart)

    def vol(t):
        seen.append(t)
        return np.ones(shape, np.float32)

    res = reconstruct_tracks(list(views), F, UV, CAM, s, volumes_of=vol)
    assert seen == list(range(F)) and res.tracks.n_tracks == len(truth)
    with pytest.raises(ValueError, match=r"frame 0.*volume has shape"):
        reconstruct_tracks(list(views), F, UV, CAM, s, volumes_of=[np.ones((2, 2, 2))] * F)


def test_tracks_sit_beside_the_piv_field_in_results(case, perfect_fit):
    """``io.tracks.add_tracks``: the tracks and bins join a results.nc-like Dataset on its own
    x, y, z and pair axes, values unchanged; bins on another grid are refused."""
    import xarray as xr

    from lffsi_jax.io.tracks import add_tracks
    from lffsi_jax.track import reconstruct_tracks

    _, _, views = case
    s = _settings()
    flat = np.ones(s.flow.grid().shape, np.float32)  # the stand-in locator needs no MART
    res = reconstruct_tracks(list(views), F, UV, CAM, s, volumes_of=lambda t: flat)
    b = res.bins
    u = np.zeros((F - 1, b.z.size, b.y.size, b.x.size), np.float32)
    ds = xr.Dataset(
        {"u": (("pair", "z", "y", "x"), u)},
        coords={"x": b.x, "y": b.y, "z": b.z, "pair": np.arange(F - 1), "frame": np.arange(F)},
    )
    out = add_tracks(ds, res.tracks, b)
    np.testing.assert_array_equal(out.track_count.values, b.count)
    np.testing.assert_allclose(out.track_w.values, b.velocity[..., 2].astype(np.float32))
    np.testing.assert_allclose(out.track_position.values, res.tracks.position, atol=1e-6)
    assert out.track_position.dims == ("track", "frame", "xyz") and "u" in out
    with pytest.raises(ValueError, match="x axis"):
        add_tracks(ds.assign_coords(x=b.x + 0.5), res.tracks, b)
    with pytest.raises(ValueError, match="frame pairs"):
        add_tracks(ds.isel(pair=slice(0, 2)), res.tracks, b)


def test_cli_track_fit_link_and_bin_flags(case, capsys, tmp_path):
    """The ``[tracking]`` keys that were config-only reach the settings through their flags
    (extend only: the old flags unchanged); defaults are the library's; a bad value names its
    flag."""
    import argparse

    from lffsi_jax.cli import track as cli
    from lffsi_jax.track import TrackSettings

    parser = argparse.ArgumentParser()
    cli.add_parser(parser.add_subparsers())
    base = ["track", "v.npy", "--camera", "c.toml", "--out", "o"]
    vol = dict(raw=False, n_views=len(UV), volume_mm=(-1, 1, -1, 1, -1, 1), voxel_mm=0.1)
    lib = _settings()
    s = cli._build(parser.parse_args(base))(CAM, **vol)
    assert s.shake and not s.locate.split and float(s.locate.max_intensity_ratio) == 1.5
    assert s.shake == lib.shake and s.locate.split == lib.locate.split
    for key in cli.TRACK_FLAGS:
        assert getattr(s.link, key) == getattr(TrackSettings(), key), key
    flags = ["--no-shake", "--max-intensity-ratio", "2.5", "--split", "--outlier-sigma", "3"]
    flags += ["--max-sigma-ratio", "2", "--bin-weights", "inverse_variance"]
    flags += ["--bin-statistic", "median", "--max-chi2", "6", "--search-radius", "0.2"]
    s = cli._build(parser.parse_args([*base, *flags]))(CAM, **vol)
    assert not s.shake and s.locate.split and float(s.locate.max_intensity_ratio) == 2.5
    ls = s.link
    assert (ls.outlier_sigma, ls.max_sigma_ratio, ls.max_chi2) == (3.0, 2.0, 6.0)
    assert ls.bin_weights == "inverse_variance" and ls.bin_statistic == "median"
    assert ls.search_radius_mm == 0.2 and not s.locate.pixel_area  # given views: point model
    assert s.locate.covariance == lib.locate.covariance
    s = cli._build(parser.parse_args([*base, "--covariance", "neighbours"]))(CAM, **vol)
    assert s.locate.covariance == "neighbours"
    d, _, _ = case
    cam = ["--camera", str(d / "camera.toml"), "--out", str(tmp_path / "o")]
    for flag, value in (("--max-intensity-ratio", "-1"), ("--max-chi2", "-2")):
        assert main(["track", str(d / "views.npy"), *cam, *ARGS, flag, value]) == 1
        assert flag in capsys.readouterr().err
