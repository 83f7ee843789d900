"""``lffsi flow`` on raw TIFF frames, end to end through the command line: ``lffsi synth`` (a
tiny vortex-ring data set with a static speckled plate behind the particles) → ``lffsi
calibrate`` → ``lffsi flow`` on the raw frame folder (``--dark``, ``--background min``), and
``lffsi separate`` → ``lffsi flow`` on its ``particles.tif``; both checked against the analytic
displacement of ``truth/truth.nc``."""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr

from lffsi_jax.cli.main import main
from lffsi_jax.synth import VortexRing

# 40×40 lenslets (6.2 mm field), particles 0.2 mm in diameter (≈ 1.3 microlenses: point particles
# would be one-lenslet spikes in every view, which MART cannot place below a lenslet) in a 6×6×4 mm
# box; a large ring (R = 8 mm) so the 4.8×4.8×3.6 mm volume sees a smooth, mostly axial flow of
# ≈ 0.38 mm/frame (2.5 voxels); a static plate at z = 6 mm, removed by one POD mode.
SYNTH = """
[camera]
preset = "imperx_b6620"
crop = [40, 40]
[sequence]
n_frames = 4
seed = 0
[particles]
density_ppm = 0.3
volume_mm = [[-3.0, 3.0], [-3.0, 3.0], [-2.0, 2.0]]
rays = 1024
diameter_mm = 0.2
[flow]
radius_mm = 8.0
core_mm = 2.5
circulation_mm2 = 4.8
[surface]
kind = "plate"
motion = "static"
z_mm = 6.0
counts = 300.0
samples_per_pixel = 4
[target]
depths_mm = [-8.0, -4.0, 0.0, 4.0, 8.0]
pitch_mm = 1.0
dot_diameter_mm = 0.45
samples_per_pixel = 8
"""

FLOW = [
    "--volume",
    "-2.4",
    "2.4",
    "-2.4",
    "2.4",
    "-1.8",
    "1.8",
    "--voxel",
    "0.15",
    "--windows",
    "16",
    "--overlaps",
    "8",
    "--iterations",
    "6",
    "--uv-radius",
    "3",
    "--quiet",
]


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("flow_raw")
    (d / "synth.toml").write_text(SYNTH)
    ds = d / "ds"
    assert main(["synth", str(d / "synth.toml"), "--out", str(ds), "--quiet"]) == 0
    assert (
        main(
            [
                "calibrate",
                "--white",
                str(ds / "white.tif"),
                "--dark",
                str(ds / "dark.tif"),
                "--target",
                str(ds / "target.toml"),
                "--camera",
                str(ds / "camera.toml"),
                "--out",
                str(d / "cal.npz"),
                "--uv-radius",
                "3",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "separate",
                str(ds / "frames"),
                "--out",
                str(d / "sep"),
                "--modes",
                "1",
                "--float32",
                "--no-progress",
            ]
        )
        == 0
    )
    return d


def _errors(flow_nc: Path, truth_nc: Path):
    """(measured − analytic) at every vector of every pair, and the analytic field:
    (m, 3) mm/frame each."""
    ds, tr = xr.open_dataset(flow_nc), xr.open_dataset(truth_nc)
    ring = VortexRing(
        tr.attrs["vortex_center_mm"],
        tr.attrs["vortex_axis"],
        tr.attrs["vortex_radius_mm"],
        tr.attrs["vortex_core_mm"],
        tr.attrs["vortex_circulation_mm2_per_frame"],
    )
    z, y, x = np.meshgrid(ds.z.values, ds.y.values, ds.x.values, indexing="ij")
    true = np.asarray(ring.velocity(jnp.asarray(np.stack([x, y, z], -1), jnp.float32)))
    meas = np.stack([ds[c].values for c in "uvw"], -1)  # (pair, z, y, x, 3)
    ds.close()
    tr.close()
    return (meas - true[None]).reshape(-1, 3), np.broadcast_to(true[None], meas.shape).reshape(
        -1, 3
    )


@pytest.mark.slow  # ≈ 45 s with the fixture: synth + calibrate + MART/PIV compile
def test_flow_on_raw_frame_folder(calibrated, capsys):
    d = calibrated
    out = d / "out_raw"
    rc = main(
        [
            "flow",
            str(d / "ds" / "frames"),
            "--calibration",
            str(d / "cal.npz"),
            "--dark",
            str(d / "ds" / "dark.tif"),
            "--background",
            "min",
            "--out",
            str(out),
            *FLOW,
        ]
    )
    assert rc == 0, capsys.readouterr().err
    err, true = _errors(out / "flow.nc", d / "ds" / "truth" / "truth.nc")
    assert (
        err.shape == (3 * 18, 3) and np.sqrt(np.mean(true[:, 0] ** 2)) > 0.35
    )  # 3 pairs of 3×3×2 vectors
    # 29 views of a 40×40-lenslet crop, 16³-voxel windows with ≈ 14 particles, the static plate
    # removed by the per-pixel minimum over the 4 frames: the mean displacement (0.38 mm/frame) to
    # within 0.03 mm (1/5 voxel; measured ≤ 0.018) and the rms error of each component below
    # 0.06 mm (0.4 voxel, 16 % of the displacement; measured 0.02–0.04)
    np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=0.03)
    assert np.all(np.sqrt(np.mean(err**2, axis=0)) < 0.06), np.sqrt(np.mean(err**2, axis=0))


@pytest.mark.slow
def test_flow_on_separated_particles_tif(calibrated, capsys):
    d = calibrated
    out = d / "out_sep"
    rc = main(
        [
            "flow",
            str(d / "sep" / "particles.tif"),
            "--calibration",
            str(d / "cal.npz"),
            "--background",
            "min",
            "--out",
            str(out),
            *FLOW,
        ]
    )
    assert rc == 0, capsys.readouterr().err
    err, _ = _errors(out / "flow.nc", d / "ds" / "truth" / "truth.nc")
    # a POD of only 4 frames: mode 1 (the mean) holds 1/4 of every particle, so the separated
    # frames carry dark "holes" of the other frames' particles that bias PIV toward zero; bounds
    # twice those of the raw-frame case (measured: mean ≤ 0.03, rms ≤ 0.08 mm/frame)
    np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=0.06)
    assert np.all(np.sqrt(np.mean(err**2, axis=0)) < 0.12), np.sqrt(np.mean(err**2, axis=0))


def test_flow_raw_bad_inputs(calibrated, capsys, tmp_path):
    from lffsi_jax.io.tiff import read_tiff, write_tiff

    d = calibrated
    cal = ["--calibration", str(d / "cal.npz"), "--out", str(tmp_path / "o")]
    frame = read_tiff(d / "ds" / "frames" / "frame_00000.tif")

    def run(path, *extra, args=FLOW):
        rc = main(["flow", str(path), *cal, *extra, *args])
        return rc, capsys.readouterr().err

    # the calibration's target spans z ∈ [−8, 8] mm: a volume reaching z = 12 mm is refused, naming
    # --volume and the calibration file
    far = FLOW.copy()
    far[6] = "12"
    rc, err = run(d / "ds" / "frames", args=far)
    assert (
        rc == 1
        and "--volume z" in err
        and "cal.npz" in err
        and "not covered by the calibration" in err
    )
    # all-zero particle frames
    write_tiff(tmp_path / "zeros.tif", np.zeros((2, *frame.shape), np.float32))
    rc, err = run(tmp_path / "zeros.tif")
    assert rc == 1 and "zeros.tif: frame 0 is an empty particle image" in err
    # frames of a different size than the calibration's sensor
    write_tiff(tmp_path / "small.tif", np.ones((2, 100, 100), np.float32))
    rc, err = run(tmp_path / "small.tif")
    assert rc == 1 and "small.tif: frames are 100×100 px" in err and "cal.npz" in err
    # a folder whose frames differ in shape
    folder = tmp_path / "mixed"
    folder.mkdir()
    write_tiff(folder / "f0.tif", frame)
    write_tiff(folder / "f1.tif", frame[:-14])
    rc, err = run(folder)
    assert rc == 1 and "f1.tif" in err and "differs from" in err
    # a dark frame of the wrong size, and dark for perspective-view input
    write_tiff(tmp_path / "dark.tif", np.zeros((10, 10), np.uint16))
    rc, err = run(d / "ds" / "frames", "--dark", str(tmp_path / "dark.tif"))
    assert rc == 1 and "--dark" in err and "dark.tif" in err
    np.save(tmp_path / "views.npy", np.ones((2, 9, 40, 40), np.float32))
    rc, err = run(tmp_path / "views.npy", "--dark", str(d / "ds" / "dark.tif"))
    assert rc == 1 and "raw TIFF frames only" in err
    # a background that removes everything
    two = tmp_path / "two"
    two.mkdir()
    for i in range(2):
        write_tiff(two / f"f{i}.tif", frame)
    rc, err = run(two, "--background", "min")
    assert rc == 1 and "empty after removing the background ('min')" in err
    rc, err = run(two, "--background", "median")
    assert rc == 1 and "median background needs at least 3 frames" in err
