"""Bad input to ``lffsi run``: clear message naming the file/key, non-zero exit, nothing written
or damaged (checks run before any output is created)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import tifffile

from lffsi_jax.cli.main import main
from lffsi_jax.io.camera_file import save_camera
from lffsi_jax.optics import crop, imperx_b6620


@pytest.fixture
def data(tmp_path, rng) -> Path:
    """A syntactically valid real-data folder (12-bit camera cropped to 6×4 lenslets)."""
    cam = crop(imperx_b6620(), 6, 4)
    save_camera(cam, tmp_path / "camera.toml")
    shape = (int(cam.height_px), int(cam.width_px))
    img = lambda: rng.integers(0, 4000, shape, dtype=np.uint16)  # noqa: E731
    tifffile.imwrite(tmp_path / "white.tif", img())
    tifffile.imwrite(tmp_path / "target_z0.tif", img())
    (tmp_path / "target.toml").write_text(
        '[target]\nkind = "dot_grid"\npitch_mm = 1.0\ndot_diameter_mm = 0.45\n'
        '[[positions]]\nfile = "target_z0.tif"\nz_mm = 0.0\n'
    )
    (tmp_path / "frames").mkdir()
    for k in range(3):
        tifffile.imwrite(tmp_path / "frames" / f"f{k}.tif", img())
    (tmp_path / "run.toml").write_text(
        '[input]\nframes = "frames"\nwhite = "white.tif"\ntarget = "target.toml"\n'
        'camera = "camera.toml"\n[output]\ndir = "out"\n'
    )
    # a previous run's result that a failed run must leave intact
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "results.nc").write_bytes(b"previous results")
    return tmp_path


def _run(data: Path, capsys) -> tuple[int, str]:
    rc = main(["run", str(data / "run.toml"), "--out", str(data / "out"), "--quiet"])
    return rc, capsys.readouterr().err


def _untouched(data: Path) -> None:
    assert sorted(p.name for p in (data / "out").iterdir()) == ["results.nc"]
    assert (data / "out" / "results.nc").read_bytes() == b"previous results"


def test_config_typo_names_the_key_and_file(data, capsys):
    (data / "run.toml").write_text("[flow]\nvoxel_mn = 0.1\n")
    rc, err = _run(data, capsys)
    assert rc == 1 and "run.toml" in err and "flow.voxel_mn" in err and "unknown key" in err
    _untouched(data)


def test_config_bad_value_and_conflicting_sources(data, capsys):
    (data / "run.toml").write_text("[flow]\nrelaxation = 3.0\n")
    rc, err = _run(data, capsys)
    assert rc == 1 and "flow.relaxation" in err
    (data / "run.toml").write_text('[input]\nsynthetic = "x.toml"\nframes = "frames"\n')
    rc, err = _run(data, capsys)
    assert rc == 1 and "either 'synthetic' or real data" in err
    _untouched(data)


def test_missing_file(data, capsys):
    (data / "white.tif").unlink()
    rc, err = _run(data, capsys)
    assert rc == 1 and "white.tif" in err and "no such file" in err
    _untouched(data)


def test_wrong_bit_depth(data, capsys):
    tifffile.imwrite(
        data / "frames" / "f1.tif",
        np.full(tifffile.imread(data / "white.tif").shape, 5000, np.uint16),
    )
    rc, err = _run(data, capsys)
    assert rc == 1 and "f1.tif" in err and "12-bit" in err
    _untouched(data)


def test_frames_of_mixed_shapes(data, capsys):
    tifffile.imwrite(data / "frames" / "f2.tif", np.zeros((10, 12), np.uint16))
    rc, err = _run(data, capsys)
    assert rc == 1 and "f2.tif" in err and "shape" in err
    _untouched(data)


def test_truncated_tiff(data, capsys):
    f = data / "frames" / "f0.tif"
    f.write_bytes(f.read_bytes()[:200])
    rc, err = _run(data, capsys)
    assert rc == 1 and "f0.tif" in err
    _untouched(data)


def test_float_frames_rejected(data, capsys):
    tifffile.imwrite(
        data / "frames" / "f1.tif", np.zeros(tifffile.imread(data / "white.tif").shape, np.float32)
    )
    rc, err = _run(data, capsys)
    assert rc == 1 and "f1.tif" in err and "integer" in err
    _untouched(data)


def test_missing_target_image_and_frames_folder(data, capsys):
    (data / "target_z0.tif").unlink()
    rc, err = _run(data, capsys)
    assert rc == 1 and "target_z0.tif" in err
    _untouched(data)
    for f in (data / "frames").iterdir():
        f.unlink()
    (data / "frames").rmdir()
    rc, err = _run(data, capsys)
    assert rc == 1 and "frames" in err and "no such folder" in err
    _untouched(data)


def test_single_frame_is_too_few(data, capsys):
    for k in (1, 2):
        (data / "frames" / f"f{k}.tif").unlink()
    rc, err = _run(data, capsys)
    assert rc == 1 and "at least 2 raw frames" in err and "found 1" in err
    _untouched(data)


def test_broken_toml_names_the_file(data, capsys):
    (data / "run.toml").write_text("[flow]\nvoxel_mm = \n")
    rc, err = _run(data, capsys)
    assert rc == 1 and "run.toml" in err
    _untouched(data)


def test_truncated_target_image(data, capsys):
    f = data / "target_z0.tif"
    f.write_bytes(f.read_bytes()[:300])
    rc, err = _run(data, capsys)
    assert rc == 1 and "target_z0.tif" in err
    _untouched(data)


def test_bad_surface_depth_range_names_the_key(data, capsys):
    (data / "run.toml").write_text("[surface]\nz_range_mm = [20.0, 5.0]\n")
    rc, err = _run(data, capsys)
    assert rc == 1 and "surface.z_range_mm" in err and "lower < upper" in err
    _untouched(data)


@pytest.mark.parametrize("section", ["surface", "flow"])
def test_windows_without_one_overlap_per_pass_names_the_section(data, capsys, section):
    (data / "run.toml").write_text(f"[{section}]\nwindows = [32, 16]\noverlaps = [16]\n")
    rc, err = _run(data, capsys)
    assert rc == 1 and section in err and "one value per pass" in err
    _untouched(data)


def test_dry_run_checks_and_describes_without_writing(data, capsys):
    args = ["run", str(data / "run.toml"), "--out", str(data / "out"), "--dry-run"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "real data: 3 frames" in out and "(all checked)" in out and str(data / "out") in out
    _untouched(data)
    (data / "frames" / "f1.tif").write_bytes(b"not a tiff")  # a dry run still checks the inputs
    assert main(args) == 1
    assert "f1.tif" in capsys.readouterr().err
    _untouched(data)
    assert main(["run", "--dry-run", "--out", str(data / "out")]) == 0  # the built-in default
    assert "synthetic data:" in capsys.readouterr().out
    _untouched(data)
