"""Synthetic calibration end to end: rendered dot target → grid → views → dots → DLFC →
triangulation, and ``lffsi calibrate``.

Errors in lenslets (= perspective-view pixels), mm and microlenses."""

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomli_w

from lffsi_jax.calib import (
    Correspondences,
    axis_shift,
    depth_correspondences,
    fit_dlfc,
    group_by_point,
    load_calibration,
    load_target,
    triangulate,
    view_grid,
)
from lffsi_jax.cli.main import main
from lffsi_jax.io.camera_file import load_camera
from lffsi_jax.io.tiff import read_tiff, write_tiff
from lffsi_jax.lightfield import fit_grid, perspective_views
from lffsi_jax.optics import render_surface
from lffsi_jax.synth._config import SynthConfig
from lffsi_jax.synth._dataset import write_dataset
from lffsi_jax.synth._surfaces import Plate
from lffsi_jax.synth._textures import DotGridTexture

DEPTHS = [-20.0, -10.0, 0.0, 10.0, 20.0]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("calib_ds")
    cfg = SynthConfig.model_validate(
        {
            "camera": {"crop": [40, 28]},
            "sequence": {"n_frames": 1},
            "particles": None,
            "flow": {"kind": "none"},
            "surface": {"kind": "none"},
            "target": {"depths_mm": DEPTHS, "samples_per_pixel": 32},
        }
    )
    write_dataset(cfg, out, progress=False)
    return out


@pytest.fixture(scope="module")
def calibrated(dataset):
    cam = load_camera(dataset / "camera.toml")
    white = read_tiff(dataset / "white.tif").astype(np.float32)
    dark = read_tiff(dataset / "dark.tif").astype(np.float32)
    grid = fit_grid(white, dark, lattice="rectangular")
    tg = load_target(dataset / "target.toml")
    uv = view_grid(5)
    axis = np.asarray(grid.to_st(cam.sensor_to_pixel(jnp.zeros(2))))

    def corr(img, z, white_img):
        views, st = perspective_views(
            img, grid, uv, dark=dark if white_img is not None else None, white=white_img
        )
        return depth_correspondences(
            np.asarray(views),
            np.asarray(st),
            uv,
            z,
            pitch_mm=tg.pitch_mm,
            axis_st=axis,
            shifts=axis_shift(cam, z, uv),
            sign=-1.0,
        )

    cs = [
        corr(read_tiff(f).astype(np.float32), z, white)
        for f, z in zip(tg.files, tg.z_mm, strict=True)
    ]
    model, report = fit_dlfc(*Correspondences.concat(cs), order=3)
    return cam, grid, uv, cs, model, report, corr


def test_reprojection_rms(calibrated):
    *_, report, _ = calibrated
    # 2D RMS in lenslets (= perspective-view pixels); the render's Monte-Carlo noise (32 spp)
    # dominates: ≈ 0.01 at z = 0, ≈ 0.03 at ±20 mm
    assert report.rms < 0.05, report.rms_per_depth
    assert np.all(report.rms_per_depth < 0.05) and report.depths.tolist() == DEPTHS
    assert np.all(report.points_per_depth > 10 * 81)  # every depth: ≳ 10 dots in each of 81 views


def _triangulated_errors(model, cam, uv, corr):
    pts, st, valid = group_by_point(corr, uv)
    seen = valid.sum(axis=1) >= 20  # dots near the view edges leave some views by parallax
    res = triangulate(model, st[seen], uv, valid[seen])
    return np.asarray(res.xyz) - pts[seen], int(seen.sum()), bool(np.all(np.asarray(res.converged)))


def test_triangulated_dot_centres(calibrated):
    cam, _, uv, cs, model, _, _ = calibrated
    ml = float(cam.object_pitch)  # one microlens in object space, mm
    for z, c in zip(DEPTHS, cs, strict=True):
        err, n, converged = _triangulated_errors(model, cam, uv, c)
        rms = np.sqrt(np.mean(err**2, axis=0))
        print(f"z={z:+.0f} mm: {n} dots, rms x,y,z = {rms} mm = {rms / ml} microlenses")
        assert n >= 6 and converged
        # lateral: the ≈ 0.03-lenslet detection noise averaged over ≥ 20 views → ≤ 0.05 microlenses
        assert rms[0] < 0.05 * ml and rms[1] < 0.05 * ml
        # depth: ∂s/∂z at the outer views is ≈ 1/25 of ∂s/∂x, so σ_z ≈ 50 σ_x: ≤ 1 microlens
        assert rms[2] < 1.0 * ml


def test_model_mismatch(calibrated, key):
    """Test images differ from the calibration images: new depths, 16 instead of 32 samples per
    pixel, no sensor noise, and a vignetting stop that darkens the outer views."""
    cam, _, uv, _, model, _, corr = calibrated
    vign = eqx.tree_at(
        lambda c: (c.stop_distance, c.stop_diameter),
        cam,
        (jnp.asarray(20.0), jnp.asarray(0.8 * float(cam.aperture))),
    )
    ml = float(cam.object_pitch)
    for i, z in enumerate((-15.0, 5.0)):
        img = 2500.0 * render_surface(
            vign,
            Plate(z, DotGridTexture(1.0, 0.45)),
            jax.random.fold_in(key, i),
            samples_per_pixel=16,
        )
        err, n, converged = _triangulated_errors(model, cam, uv, corr(np.asarray(img), z, None))
        rms = np.sqrt(np.mean(err**2, axis=0))
        print(f"mismatch z={z:+.0f} mm: {n} dots, rms x,y,z = {rms / ml} microlenses")
        # 16 spp (noisier) and vignetting (asymmetric blobs in the outer views): 2× the bounds above
        assert (
            n >= 6 and converged and rms[0] < 0.1 * ml and rms[1] < 0.1 * ml and rms[2] < 2.0 * ml
        )


def _cli(d: Path, target: Path, out: Path, *extra) -> int:
    return main(
        [
            "calibrate",
            "--white",
            str(d / "white.tif"),
            "--dark",
            str(d / "dark.tif"),
            "--target",
            str(target),
            "--camera",
            str(d / "camera.toml"),
            "--out",
            str(out),
            *extra,
        ]
    )


def test_cli_end_to_end(dataset, tmp_path, capsys):
    out = tmp_path / "cal.npz"
    assert _cli(dataset, dataset / "target.toml", out, "--order", "3") == 0
    text = capsys.readouterr().out
    assert "reprojection RMS" in text and "+20.000" in text
    cal = load_calibration(out)
    assert cal.dlfc.order == 3 and float(cal.report["rms"]) < 0.05
    assert cal.dlfc.z_order == 0  # 5 target depths: too few for the default depth terms (≥ 7)
    assert cal.grid.n_s == 40 and cal.grid.n_t == 28
    assert set(cal.provenance["inputs"]) >= {"white", "dark", "camera", "target", "position[0]"}
    assert (
        len(cal.provenance["inputs"]["white"]["sha256"]) == 64
        and "lffsi_jax" in cal.provenance["software"]
    )


def test_cli_order_auto_reports_the_held_out_rms(dataset, tmp_path, capsys):
    import json

    out = tmp_path / "cal.npz"
    assert _cli(dataset, dataset / "target.toml", out, "--order", "auto") == 0
    text = capsys.readouterr().out
    assert "order auto, held-out RMS of the dots: order 3" in text
    doc = json.loads((tmp_path / "cal.report/report.json").read_text())
    cv = {int(k): v for k, v in doc["dlfc"]["held_out_rms_by_order"].items()}
    assert set(cv) == {3, 4} and all(0 < e < 0.06 for e in cv.values())
    assert load_calibration(out).dlfc.order == min(cv, key=cv.get)  # the lower held-out RMS


def test_cli_bad_inputs(dataset, tmp_path, capsys):
    doc = {
        "target": {"kind": "dot_grid", "pitch_mm": 1.0},
        "positions": [{"file": str(dataset / "calib/z+0.000.tif"), "z_mm": 0.0}],
    }
    bad = tmp_path / "missing_key.toml"
    bad.write_text(tomli_w.dumps(doc))
    assert _cli(dataset, bad, tmp_path / "a.npz") == 1
    assert (
        "missing_key.toml: target.dot_diameter_mm: missing required key" in capsys.readouterr().err
    )

    doc["target"]["dot_diameter_mm"] = 0.45
    one = tmp_path / "one_depth.toml"
    one.write_text(tomli_w.dumps(doc))
    assert _cli(dataset, one, tmp_path / "b.npz") == 1
    err = capsys.readouterr().err
    assert (
        "one_depth.toml" in err and "ill-conditioned" in err and "z takes 1 distinct value" in err
    )

    blank = tmp_path / "blank.tif"
    write_tiff(blank, read_tiff(dataset / "dark.tif"))
    doc["positions"] = [{"file": "blank.tif", "z_mm": 0.0}]
    nodots = tmp_path / "no_dots.toml"
    nodots.write_text(tomli_w.dumps(doc))
    assert _cli(dataset, nodots, tmp_path / "c.npz") == 1
    err = capsys.readouterr().err
    assert "no dots" in err and "view (0, 0) of " in err and "blank.tif (z = +0.000 mm)" in err, err
    assert (tmp_path / "c.report/report.json").is_file()  # the report says why
    assert not (tmp_path / "c.npz").exists()
