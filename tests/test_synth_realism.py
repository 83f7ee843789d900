"""Sensor and camera realism of synthetic data sets: black level 0, saturation and gain, PRNU,
dark-signal non-uniformity, hot and dead pixels, dark subtraction, imperfect microlens arrays and
the nominal camera file — each against a noise model prediction or an independent estimator."""

import math
import tomllib

import jax
import numpy as np
import pytest
import tifffile
import xarray as xr
from scipy.stats import norm

from lffsi_jax import lightfield as lf
from lffsi_jax import optics as o
from lffsi_jax import synth
from lffsi_jax.io.camera_file import load_camera


def test_black_level_zero_clips_the_background():
    rng = np.random.default_rng(0)
    zeros = np.zeros((200, 200))
    for black in (0.0, 1.0):
        dark = synth.sensor_readout(zeros, rng, read_noise=2.0, offset=black)
        # rint(black + N(0, 2)) ≤ 0 ⇔ N < 0.5 − black: the clipped-Gaussian mass at 0
        expect = norm.cdf((0.5 - black) / 2.0)
        frac = float(np.mean(dark == 0))
        assert abs(frac - expect) < 5 * math.sqrt(expect * (1 - expect) / dark.size)  # binomial 5σ
    assert np.mean(synth.sensor_readout(zeros, rng, read_noise=2.0, offset=10.0) == 0) < 1e-3


@pytest.mark.parametrize("gain", [1.0, 1.6])
def test_saturation_and_gain_follow_the_noise_model(gain):
    rng = np.random.default_rng(1)
    mu = np.tile(
        np.linspace(1500.0, 3500.0, 400), (100, 1)
    )  # counts, a ramp through the clip level
    sat, black, rn = 3400, 10.0, 3.0
    raw = synth.sensor_readout(
        mu, rng, read_noise=rn, offset=black, gain=gain, saturation=sat
    ).astype(float)
    assert raw.max() == sat
    # clip probability per pixel: Normal(black + g·μ, g²(μ + rn²)) above sat − 0.5
    # (Poisson ≈ Normal at μ > 1000)
    sd = gain * np.sqrt(mu + rn**2)
    p = norm.sf((sat - 0.5 - black - gain * mu) / sd)
    n_clip = np.sum(raw == sat)
    assert abs(n_clip - p.sum()) < 5 * np.sqrt(np.sum(p * (1 - p))) + 5
    assert n_clip > 1000  # the ramp crosses the clip level at both gains
    # unclipped pixels (μ ≤ 1750: ≥ 5σ below the clip): photon transfer, mean g·μ + black and
    # variance g²(μ + rn²) + 1/12 (rounding)
    low = mu[:, :50]
    resid = raw[:, :50] - black - gain * low
    assert abs(resid.mean()) < 5 * np.sqrt(np.mean(sd[:, :50] ** 2) / resid.size)
    var = np.var(resid) / np.mean(sd[:, :50] ** 2 + 1 / 12)
    assert abs(var - 1) < 5 * np.sqrt(2 / resid.size)


def test_prnu_is_recovered_from_two_flat_fields():
    """EMVA 1288 style: the difference of two flats removes the fixed pattern and measures the
    temporal noise; the rest of the flat's variance is the PRNU."""
    shape, mu, sigma = (256, 256), 2500.0, 0.02
    pat = synth.sensor_pattern(shape, seed=5, prnu=sigma)
    rng = np.random.default_rng(3)
    a, b = (
        synth.sensor_readout(
            np.full(shape, mu), rng, read_noise=2.0, offset=10.0, pattern=pat
        ).astype(float)
        for _ in range(2)
    )
    temporal = np.var(a - b) / 2
    prnu = math.sqrt(max(np.var((a + b) / 2) - temporal / 2, 0)) / (np.mean(a) - 10.0)
    # sampling error of a variance from n = 65536 pixels: √(2/n) ≈ 0.6 % of σ²
    assert abs(prnu - sigma) < 0.03 * sigma
    # the map itself: correlation of the mean flat with the true gain map, as the noise predicts
    # (σ_PRNU / √(σ_PRNU² + σ_temporal²/2 relative); 0.82 here)
    per_pixel = (a + b) / 2 / mu
    expect = sigma / math.sqrt(sigma**2 + temporal / 2 / mu**2)
    assert abs(np.corrcoef(per_pixel.ravel(), pat.gain.ravel())[0, 1] - expect) < 0.01


def test_dark_pattern_columns_and_rows_are_recovered():
    shape = (300, 400)
    pat = synth.sensor_pattern(shape, seed=2, dsnu=1.5, column=2.0, row=1.0)
    rng = np.random.default_rng(4)
    darks = np.stack(
        [
            synth.sensor_readout(np.zeros(shape), rng, read_noise=2.0, offset=50.0, pattern=pat)
            for _ in range(4)
        ]
    ).astype(float)
    mean = darks.mean(0)
    # column means average the rows: σ of the column profile = column σ (+ small residue)
    col = mean.mean(0) - mean.mean()
    row = mean.mean(1) - mean.mean()
    true_col = pat.offset.mean(0) - pat.offset.mean()
    true_row = pat.offset.mean(1) - pat.offset.mean()
    assert np.corrcoef(col, true_col)[0, 1] > 0.99 and np.corrcoef(row, true_row)[0, 1] > 0.95
    assert abs(np.std(true_col) - 2.0) < 5 * 2.0 / math.sqrt(2 * shape[1]) + 0.1
    # per-pixel DSNU: what remains after rows and columns, minus the averaged read noise
    resid = mean - mean.mean(0, keepdims=True) - mean.mean(1, keepdims=True) + mean.mean()
    dsnu = math.sqrt(np.var(resid) - (4 / 12 + 4.0) / 4)
    assert abs(dsnu - 1.5) < 0.05


def test_hot_and_dead_pixels_are_fixed_and_reproducible():
    shape = (120, 150)
    a = synth.sensor_pattern(shape, seed=7, hot_fraction=0.002, dead_fraction=0.001)
    b = synth.sensor_pattern(shape, seed=7, hot_fraction=0.002, dead_fraction=0.001, prnu=0.01)
    c = synth.sensor_pattern(shape, seed=8, hot_fraction=0.002, dead_fraction=0.001)
    assert a.hot.sum() == round(0.002 * 18000) and a.dead.sum() == round(0.001 * 18000)
    assert not (a.hot & a.dead).any()
    assert np.array_equal(a.hot, b.hot) and np.array_equal(a.dead, b.dead)  # other terms leave them
    assert not np.array_equal(a.hot, c.hot)
    rng = np.random.default_rng(0)
    for img in (np.zeros(shape), np.full(shape, 1000.0)):
        raw = synth.sensor_readout(img, rng, saturation=3000, pattern=a)
        assert (raw[a.hot] == 3000).all() and (raw[a.dead] == 0).all()
    assert synth.sensor_pattern(shape, seed=7) is None


def tiny(**over):
    base = {
        "camera": {"crop": [14, 10]},
        "sequence": {"n_frames": 1},
        "particles": {"density_ppm": 0.3, "volume_mm": [[-1, 1], [-0.7, 0.7], [-4, 4]], "rays": 16},
        "surface": {"samples_per_pixel": 4, "motion": "static"},
        "target": {"enabled": False},
        "output": {"components": False},
        "sensor": {"white_samples_per_pixel": 16},
    }
    for k, v in over.items():
        base[k] = {**base.get(k, {}), **v}
    return synth.SynthConfig.model_validate(base)


def test_realistic_dataset_end_to_end(tmp_path):
    cfg = tiny(
        particles={"density_ppm": 0.0},
        surface={"kind": "none"},
        camera={
            "mla_rotation_deg": 0.4,
            "lenslet_jitter": 0.03,
            "missing_lenslets": 2,
            "dim_lenslets": 2,
            "distortion_k1": 2e-3,
            "natural_vignetting": True,
            "pixels_per_lenslet": 11.5,
        },
        sensor={
            "dark_offset_counts": 0.0,
            "saturation_counts": 3200,
            "white_counts": 3100.0,
            "hot_pixel_fraction": 0.001,
            "dead_pixel_fraction": 0.001,
            "prnu_percent": 1.0,
            "column_offset_counts": 1.0,
        },
    )
    out = synth.write_dataset(cfg, tmp_path / "ds", progress=False)
    white, dark = tifffile.imread(out / "white.tif"), tifffile.imread(out / "dark.tif")
    frame = tifffile.imread(out / "frames/frame_00000.tif")
    ds = xr.open_dataset(out / "truth/truth.nc")
    hot, dead = ds.hot_pixel.values.astype(bool), ds.dead_pixel.values.astype(bool)
    assert hot.sum() == round(0.001 * white.size)
    for img in (white, dark, frame):  # the same pixels in every image of the set
        assert img.max() <= 3200 and (img[hot] == 3200).all() and (img[dead] == 0).all()
    assert np.mean(dark == 0) > 0.4  # black level 0 with read noise 2: ≈ Φ(0.25) = 0.6 clip at 0
    assert np.mean(white == 3200) > 0.01  # bright microimage cores clip
    # the written camera is the nominal one: no rotation, no distortion, the design pixel pitch
    nominal = load_camera(out / "camera.toml")
    assert float(nominal.lattice.rotation) == 0.0 and nominal.distortion is None
    np.testing.assert_allclose(float(nominal.pixels_per_lenslet), 11.5, rtol=1e-6)
    assert "distortion_k1" not in (out / "camera.toml").read_text()
    true = tomllib.loads(ds.attrs["true_camera"])
    assert true["main_lens"]["distortion_k1"] == pytest.approx(2e-3)
    assert ds.attrs["true_mla_rotation_deg"] == pytest.approx(0.4)
    # the white image shows the true (rotated, jittered) microimages: an independent estimator of
    # each disc's centre (circle through its edge along the dark gaps) against truth.nc's centres;
    # nominal (camera.toml) centres only seed it. Measured: slope 0.97, RMS error 0.08 px against
    # an RMS displacement of 0.40 px from the nominal centres
    t_idx, s_idx = np.indices(ds.microimage_center.shape[:2])
    inner = ((t_idx > 0) & (t_idx < t_idx.max()) & (s_idx > 0) & (s_idx < s_idx.max())).reshape(-1)
    tr = ds.lenslet_transmission.values.reshape(-1)
    use = inner & (tr == 1)
    truth = ds.microimage_center.values.reshape(-1, 2)[use]
    seed = np.asarray(nominal.microimage_centers()).reshape(-1, 2)[use]
    est = _edge_circle_centres(white.astype(float) - dark.astype(float), seed, 0.5 * 11.5)
    off = truth - seed
    assert abs(np.sum((est - seed) * off) / np.sum(off**2) - 1) < 0.06
    assert np.sqrt(np.mean((est - truth) ** 2)) < 0.12 < 0.3 < np.sqrt(np.mean(off**2))
    # lightfield.fit_grid finds the array (bounds loose on purpose; its per-lens centres follow
    # the jitter: tests/test_lightfield_real.py)
    grid = lf.fit_grid(white.astype(np.float32), dark.astype(np.float32), per_lens=True)
    assert (
        abs(float(grid.pitch_px) - 11.5) < 0.05
        and abs(math.degrees(float(grid.rotation)) - 0.4) < 0.15
    )
    truth_all = ds.microimage_center.values.reshape(-1, 2)
    # missing lenslets: dark microimages in the white image (≤ the dark background + noise)
    rows, cols = np.indices(white.shape)
    for c in truth_all[tr == 0]:
        disc = (cols - c[0]) ** 2 + (rows - c[1]) ** 2 < 9
        assert np.median(white[disc]) < 10
    ds.close()


def _edge_circle_centres(img, centres, radius):
    """Microimage centres from a least-squares (Kåsa) circle through each disc's sub-pixel edge in
    the diagonal sectors (±12°), where it borders the dark gap between discs: a straddling pixel
    with fill f puts the edge (f − 0.5) px outwards of its centre (odd error: no centre bias)."""
    rows, cols = np.indices(img.shape)
    out = []
    for c in centres:
        dx, dy = cols - c[0], rows - c[1]
        r = np.hypot(dx, dy) + 1e-9
        sel = (np.abs(r - radius) < 1.5) & (np.abs(np.degrees(np.arctan2(dy, dx)) % 90 - 45) < 12)
        f = img[sel] / np.median(img[r < 0.6 * radius])
        keep = (f > 0.05) & (f < 0.95)
        ex = cols[sel][keep] + (f[keep] - 0.5) * (dx[sel] / r[sel])[keep]
        ey = rows[sel][keep] + (f[keep] - 0.5) * (dy[sel] / r[sel])[keep]
        a = np.column_stack([2 * ex, 2 * ey, np.ones_like(ex)])
        out.append(np.linalg.lstsq(a, ex**2 + ey**2, rcond=None)[0][:2])
    return np.array(out)


def test_dark_subtracted_dataset_and_true_camera_file(tmp_path):
    cfg = tiny(
        sensor={"dark_subtraction": "int16", "dsnu_counts": 2.0},
        output={"camera": "true"},
        camera={"distortion_k1": 1e-3},
        surface={"sampling": "grid"},
        particles={"sampling": "random"},
    )
    out = synth.write_dataset(cfg, tmp_path / "ds", progress=False)
    white, dark = tifffile.imread(out / "white.tif"), tifffile.imread(out / "dark.tif")
    frame = tifffile.imread(out / "frames/frame_00000.tif")
    master = tifffile.imread(out / "truth/dark_master.tif")
    assert white.dtype == frame.dtype == dark.dtype == np.int16 and not dark.any()
    # background = (raw dark − dark frame): zero mean, both read noises and no DSNU (it cancels)
    bg = white[white < 50].astype(float)
    assert (bg < 0).mean() > 0.3 and abs(bg.mean()) < 0.3
    assert (
        abs(bg.std() - math.sqrt(2 * (4 + 1 / 12))) < 0.4
    )  # σ_read = 2 per frame, not the 2-count DSNU
    assert master.dtype == np.uint16 and master.std() > 2.3  # the master holds DSNU + read noise
    assert frame.max() > 100
    assert load_camera(out / "camera.toml").distortion is not None  # output.camera = "true"


def test_config_errors_name_the_key(tmp_path):
    with pytest.raises(ValueError, match="white_samples_per_pixel"):
        tiny(surface={"sampling": "grid"}, sensor={"white_samples_per_pixel": 32})
    with pytest.raises(ValueError, match="saturation_counts"):
        synth.build_camera(tiny(sensor={"saturation_counts": 5000}))
    with pytest.raises(ValueError, match="missing_lenslets"):
        synth.build_camera(tiny(camera={"missing_lenslets": 200}))
    with pytest.raises(ValueError, match="distortion_k1"):
        synth.build_camera(tiny(camera={"distortion_k1": -5.0}))  # folds 0.25 mm off axis
    bad = tmp_path / "bad.toml"
    bad.write_text("[sensor]\nprnu_percent = -1\n")
    with pytest.raises(ValueError, match=r"bad\.toml: sensor\.prnu_percent"):
        synth.load_synth_config(bad)


def test_default_config_builds_the_unperturbed_camera():
    """By construction: no option → the true camera is the nominal camera object, and the
    per-lenslet fields are absent (the renderers take the unchanged code path)."""
    cfg = tiny()
    true, nominal = synth.build_camera(cfg), synth.build_camera(cfg, nominal=True)
    assert (
        true.lattice.jitter is None
        and true.lattice.transmission is None
        and true.distortion is None
    )
    assert not true.natural_vignetting
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), true, nominal))
    assert float(o.crop(o.imperx_b6620(), 14, 10).pixel_pitch) == float(true.pixel_pitch)


def test_lenslet_gain_scales_each_lens_and_keeps_the_other_draws():
    """``[camera] lenslet_gain_std``: transmission × (1 + σ z), z truncated at 3σ, from its own
    seed stream (jitter, missing and dim lenslets draw as without it), reproducible; the rendered
    white's light per microimage follows it (uniform plate, 4 rays/px: correlation > 0.95; the
    gains' own spread, 8 %, is 4× the render's per-lens noise)."""
    base = {"lenslet_jitter": 0.02, "missing_lenslets": 2, "dim_lenslets": 3}
    plain = synth.build_camera(tiny(camera=base)).lattice
    lat = synth.build_camera(tiny(camera={**base, "lenslet_gain_std": 0.08})).lattice
    again = synth.build_camera(tiny(camera={**base, "lenslet_gain_std": 0.08})).lattice
    np.testing.assert_array_equal(lat.transmission, again.transmission)
    np.testing.assert_array_equal(lat.jitter, plain.jitter)
    tr, tr0 = np.asarray(lat.transmission), np.asarray(plain.transmission)
    assert ((tr == 0) == (tr0 == 0)).all() and (tr0 == 0).sum() == 2
    gain = tr[tr0 > 0] / tr0[tr0 > 0]
    # 140 lenses: the std's standard error ≈ 6 %; 3σ truncation bounds every gain
    assert abs(gain.mean() - 1) < 0.03 and 0.06 < gain.std() < 0.1
    assert gain.min() >= 1 - 0.24 - 1e-6 and gain.max() <= 1 + 0.24 + 1e-6
    with pytest.raises(ValueError, match="lenslet_gain_std"):
        tiny(camera={"lenslet_gain_std": -0.1})
    cam = synth.build_camera(tiny(camera={"lenslet_gain_std": 0.08}))
    img = np.asarray(
        o.render_surface(
            cam, synth.Plate(0.0, synth.UniformTexture()), jax.random.key(1), samples_per_pixel=4
        )
    )
    centres = np.asarray(cam.microimage_centers()).reshape(-1, 2)
    rows, cols = np.indices(img.shape)
    r = 0.35 * float(cam.pixels_per_lenslet)
    light, inside = [], []
    for cx, cy in centres:
        disc = (cols - cx) ** 2 + (rows - cy) ** 2 < r * r
        light.append(img[disc].mean() if disc.any() else np.nan)
        inside.append(r < cx < img.shape[1] - r and r < cy < img.shape[0] - r)
    light, inside = np.asarray(light), np.asarray(inside)
    g = np.asarray(cam.lattice.transmission).reshape(-1)
    assert inside.sum() > 60
    assert np.corrcoef(light[inside], g[inside])[0, 1] > 0.95
