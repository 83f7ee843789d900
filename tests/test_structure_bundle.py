"""Disparity bundling end to end on rendered speckle plates, with a DLFC calibration fitted by
``lffsi calibrate`` from rendered dot-target images (16 samples per pixel, with sensor noise),
while the test plates are rendered with 8 samples per pixel, a different key and Poisson
noise, so neither the renderer's sampling nor its noise is shared (no inverse crime).
Depth errors are given in microlenses (object_pitch = 0.154 mm for the Table 1 camera)."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lffsi_jax.calib import load_calibration, view_grid
from lffsi_jax.cli.main import main
from lffsi_jax.io.camera_file import load_camera
from lffsi_jax.io.pointcloud import HEADER, read_points_csv
from lffsi_jax.io.tiff import read_tiff, write_tiff
from lffsi_jax.lightfield import perspective_views
from lffsi_jax.optics import render_surface
from lffsi_jax.structure import BundleConfig, reconstruct
from lffsi_jax.synth import Plate, SpeckleTexture
from lffsi_jax.synth._config import SynthConfig
from lffsi_jax.synth._dataset import write_dataset

# lenslets: 42×56 views hold 4×6 windows of 16 px at 50 % overlap. The crop, the 81 views and a
# 7-depth target (a cubic DLFC with degree-5 depth terms) are the README tour's: its surface frame
# and the plain clouds here are one bundling program, compiled once per suite run (the cache).
CROP = (56, 42)
CONFIG = BundleConfig(windows=(32, 16, 16), overlaps=(16, 8, 8))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("surface_ds")
    cfg = SynthConfig.model_validate(
        {
            "camera": {"crop": list(CROP)},
            "sequence": {"n_frames": 1, "seed": 5},
            "particles": None,
            "flow": {"kind": "none"},
            "surface": {"kind": "plate", "motion": "static", "z_mm": -10.0, "samples_per_pixel": 8},
            "target": {
                "depths_mm": [-20.0, -15.0, -10.0, 0.0, 10.0, 15.0, 20.0],
                "samples_per_pixel": 16,
            },
            "output": {"components": False},
        }
    )
    write_dataset(cfg, out, progress=False)
    cal = out / "cal.npz"
    assert (
        main(
            [
                "calibrate",
                "--white",
                str(out / "white.tif"),
                "--dark",
                str(out / "dark.tif"),
                "--target",
                str(out / "target.toml"),
                "--camera",
                str(out / "camera.toml"),
                "--out",
                str(cal),
            ]
        )
        == 0
    )
    return out


@pytest.fixture(scope="module")
def plates(dataset):
    """Views of four plates (z0 mm, tilt deg) rendered independently of the calibration."""
    cam = load_camera(dataset / "camera.toml")
    cal = load_calibration(dataset / "cal.npz")
    ml = float(cam.object_pitch)
    tex = SpeckleTexture(5 * ml, 9 * ml, fill=0.6, seed=11)
    uv = view_grid(5)
    rng = np.random.default_rng(3)
    out = {}
    for i, (z0, tilt) in enumerate([(-10.0, 0.0), (12.0, 0.0), (-10.0, 30.0), (12.0, 30.0)]):
        img = 2000.0 * render_surface(
            cam, Plate(z0, tex, tilt_deg=tilt), jax.random.key(100 + i), samples_per_pixel=8
        )
        raw = rng.poisson(np.asarray(img)).astype(np.float32)
        out[(z0, tilt)] = perspective_views(raw, cal.grid, uv)[0]
    return cam, cal, uv, out


@pytest.fixture(scope="module")
def plain(plates):
    """Point clouds of the four plates with ``CONFIG`` (one compilation, shared by the tests)."""
    _, cal, uv, views = plates
    return {
        zt: reconstruct(vw, uv, cal.dlfc, jax.random.key(0), CONFIG) for zt, vw in views.items()
    }


def _errors(pc, z0, tilt):
    v = np.asarray(pc.valid)
    p = np.asarray(pc.xyz)[v]
    return p[:, 2] - (z0 + p[:, 0] * np.tan(np.deg2rad(tilt))), v


def test_bundling_recovers_plate_depth(plates, plain):
    cam = plates[0]
    ml = float(cam.object_pitch)
    for (z0, tilt), pc in plain.items():
        err, v = _errors(pc, z0, tilt)
        print(
            f"plain z0={z0:+.0f} tilt={tilt:.0f}: {v.sum()}/{v.size} valid, "
            f"bias {err.mean() / ml:+.3f}, "
            f"std {err.std() / ml:.3f} microlenses"
        )
        # never NaN points flagged valid
        assert np.all(np.isfinite(np.asarray(pc.xyz)[v])) and np.all(
            np.isnan(np.asarray(pc.xyz)[~v])
        )
        assert v.sum() >= 8
        # Measured (session 5, 56×42-lenslet crop, 7-depth calibration, 24 windows): 12–13 valid,
        # bias −0.16 … +0.07 microlenses, std 0.15–0.33 (session 4, 48×32 lenslets, 5 depths: 9–12
        # valid, bias −0.29 … +0.30, std 0.15–0.22). Session 2 allowed bias 3 and std 1.5
        # (disparities 2–3 % short, no centroid location / texture check).
        assert abs(err.mean()) < 0.6 * ml and err.std() < 0.4 * ml


def test_plain_and_icgn_depth_accuracy(plates, plain):
    cam, cal, uv, views = plates
    ml = float(cam.object_pitch)
    cfg = BundleConfig(windows=CONFIG.windows, overlaps=CONFIG.overlaps, icgn=True)
    rms = {"plain": [], "icgn": []}
    for (z0, tilt), vw in views.items():
        icgn_pc = reconstruct(vw, uv, cal.dlfc, jax.random.key(0), cfg)
        for name, pc in (("plain", plain[(z0, tilt)]), ("icgn", icgn_pc)):
            err, _ = _errors(pc, z0, tilt)
            rms[name].append(np.sqrt(np.mean(err**2)) / ml)
    plain, icgn = rms["plain"], rms["icgn"]
    print("RMS depth error, microlenses: plain", np.round(plain, 3), "ICGN", np.round(icgn, 3))
    # Measured (session 5): plain 0.17–0.37, ICGN 0.25–0.60 microlenses RMS (session 4, 5-depth
    # calibration: 0.29–0.36 and 0.22–0.58, its ±0.3 depth bias part of it); without the
    # window-overlap correction of the peak fit the plain method read every disparity 2–3 % short
    # (RMS 1.9–2.7 microlenses here).
    assert max(plain) < 0.5 and max(icgn) < 0.8


def test_cli_end_to_end_and_bad_inputs(dataset, plates, tmp_path, capsys):
    cam = plates[0]
    ml = float(cam.object_pitch)
    frames = tmp_path / "frames"
    frames.mkdir()
    write_tiff(frames / "plate.tif", read_tiff(dataset / "frames/frame_00000.tif"))
    write_tiff(frames / "blank.tif", read_tiff(dataset / "dark.tif"))  # no texture
    out = tmp_path / "out"
    assert (
        main(["surface", str(frames), "--calibration", str(dataset / "cal.npz"), "--out", str(out)])
        == 0
    )
    assert (out / "plate/points.csv").read_text().splitlines()[0] == HEADER
    pts = read_points_csv(out / "plate/points.csv")
    assert len(pts["xyz"]) >= 5 and np.all(np.isfinite(pts["xyz"]))
    assert abs(np.median(pts["xyz"][:, 2]) + 10.0) < 1.5 * ml  # the data set's plate is at -10 mm
    assert np.all((pts["confidence"] >= 0) & (pts["confidence"] <= 1))
    for name in ("points.vtp", "surface.vts", "surface.npz"):
        assert (out / "plate" / name).is_file()
    surf = np.load(out / "plate/surface.npz")
    assert abs(np.median(surf["z_mm"]) + 10.0) < 1.5 * ml and np.all(
        np.isfinite(surf["k_max_per_mm"])
    )
    # blank frame: an empty, flagged result (header only), no surface
    blank = (out / "blank/points.csv").read_text().splitlines()
    assert blank == [HEADER] and not (out / "blank/surface.vts").exists()
    assert "0 valid points" in (out / "blank/status.txt").read_text()
    # the texture and outlier flags reach the bundling: an unreachable texture drops every point,
    # switching both checks off keeps at least as many as the defaults
    n_default = len(pts["xyz"])
    for flags, check in (
        (["--min-texture", "1e9"], lambda n: n == 0),
        (["--min-texture", "0", "--outlier-threshold", "0"], lambda n: n >= n_default),
    ):
        out2 = tmp_path / f"out_{flags[1]}"
        assert (
            main(
                [
                    "surface",
                    str(frames / "plate.tif"),
                    "--calibration",
                    str(dataset / "cal.npz"),
                    "--out",
                    str(out2),
                    *flags,
                ]
            )
            == 0
        )
        assert check(len(read_points_csv(out2 / "plate/points.csv")["xyz"]))
    # a calibration from another camera (shape mismatch) is a clear error naming the frame
    other = tmp_path / "small.tif"
    write_tiff(other, np.zeros((100, 120), np.uint16))
    capsys.readouterr()
    assert (
        main(["surface", str(other), "--calibration", str(dataset / "cal.npz"), "--out", str(out)])
        == 1
    )
    err = capsys.readouterr().err
    assert "small.tif" in err and "differs from the calibration" in err
    assert (
        main(
            [
                "surface",
                str(tmp_path / "missing.tif"),
                "--calibration",
                str(dataset / "cal.npz"),
                "--out",
                str(out),
            ]
        )
        == 1
    )


def test_focal_plane_frame_is_flagged(dataset, plates, tmp_path):
    """A plate on the focal plane gives no disparity: depth is ill-posed and the triangulation's
    σ_z exceeds the 1 mm default of --max-sigma-z for most windows, which are flagged; the few
    points written lie at the plate's depth."""
    cam = load_camera(dataset / "camera.toml")
    ml = float(cam.object_pitch)
    img = 2000.0 * render_surface(
        cam,
        Plate(0.0, SpeckleTexture(5 * ml, 9 * ml, seed=2)),
        jax.random.key(7),
        samples_per_pixel=8,
    )
    write_tiff(tmp_path / "focal.tif", np.clip(np.asarray(img), 0, 4095).astype(np.uint16))
    out = tmp_path / "out"
    assert (
        main(
            [
                "surface",
                str(tmp_path / "focal.tif"),
                "--calibration",
                str(dataset / "cal.npz"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    z = read_points_csv(out / "focal/points.csv")["xyz"][:, 2]
    # measured: 13 of the windows pass, all within 0.025 mm of the plate; the rest are flagged
    assert 0 < z.size < 40 and np.all(np.abs(z) < 0.1)


def test_unbias_option_reaches_the_peak_fit(plates, plain):
    """``BundleConfig.unbias=False`` turns the window-overlap correction off: the 2–3 % disparity
    underestimate of the plain multipass correlation returns (RMS 1.9–2.7 microlenses at
    −10 / +12 mm, measured in session 2), against 0.26–0.57 with it (the default)."""
    cam, cal, uv, views = plates
    ml = float(cam.object_pitch)
    biased = BundleConfig(windows=CONFIG.windows, overlaps=CONFIG.overlaps, unbias=False)
    assert CONFIG.unbias  # the shared ``plain`` clouds are the unbiased ones
    for z0 in (-10.0, 12.0):
        rms = {}
        for unbias, pc in (
            (True, plain[(z0, 0.0)]),
            (False, reconstruct(views[(z0, 0.0)], uv, cal.dlfc, jax.random.key(0), biased)),
        ):
            err, _ = _errors(pc, z0, 0.0)
            rms[unbias] = np.sqrt(np.mean(err**2)) / ml
        assert rms[True] < 0.8 < 1.2 < rms[False], rms


@pytest.mark.realdata
def test_real_letters_lie_on_one_disparity_line(shared_data):
    """Real raw frame (plenoptomos letters, rectangular MLA, 48 px per lenslet, views of 20×27
    lenslets): the centre view against 80 others 4 … 16 px apart in the aperture. The letters lie
    near the focal plane (no parallax to see by eye between the corner views), so every view's
    disparity lies on one line through the origin with a slope near 0: all views RANSAC inliers,
    RMS residual well under the 0.2-lenslet threshold, and a textured window — the bundle model
    and the correlation on images no renderer made."""
    import imageio.v3 as iio

    from lffsi_jax.lightfield import fit_grid
    from lffsi_jax.structure import measure_disparities, ransac_slope, split_reference

    folder = shared_data / "plenoptomos_letters"
    if not folder.is_dir():
        pytest.skip("plenoptomos_letters absent")
    read = lambda n: iio.imread(folder / n).astype(np.float32)  # noqa: E731
    white, dark, raw = (
        read("letters_ULF_M1_white.png"),
        read("letters_ULF_M1_dark.png"),
        read("letters_ULF_M1.png"),
    )
    grid = fit_grid(white, dark)
    uv = np.array([[u, v] for u in range(-16, 17, 4) for v in range(-16, 17, 4)], np.float32)
    views, _ = perspective_views(raw, grid, jnp.asarray(uv), dark=dark, white=white)
    views = jnp.nan_to_num(views)[:, :, :22]  # the raw image's right-hand part is dark
    r, o = split_reference(views, uv)
    dis = measure_disparities(views[r], views[o], windows=(16,), overlaps=(0,), snr_exclusion=2)
    assert dis.disparity.shape[0] == 1 and bool(jnp.all(dis.valid))
    fit = ransac_slope(
        dis.disparity[0], jnp.asarray(uv[o]), dis.valid[0], jax.random.key(0), threshold=0.2
    )
    print(
        f"letters: slope {float(fit.slope):+.4f} lenslets/px, inliers {float(fit.fraction):.2f}, "
        f"RMS {float(fit.rms):.3f} lenslets, texture {float(dis.texture[0]):.2f}"
    )
    # measured: slope −0.001, all 80 inliers, RMS 0.047, texture 1.0
    assert abs(float(fit.slope)) < 0.01 and float(fit.fraction) == 1.0 and float(fit.rms) < 0.1
    assert float(dis.texture[0]) > 0.5
