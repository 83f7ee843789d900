"""One road for the surface stage: ``lffsi surface`` and ``lffsi run`` build their settings with
the same library function and give identical point clouds for the same frame and calibration,
on a rectangular and on a hexagonal camera (whose views are resampled at half pitch)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tifffile
from _helpers import model_grid

from lffsi_jax.calib import fit_dlfc, load_calibration, save_calibration, view_grid
from lffsi_jax.cli.main import main
from lffsi_jax.io.camera_file import save_camera
from lffsi_jax.io.pointcloud import read_points_csv
from lffsi_jax.optics import crop, imperx_b6620, project, render_surface
from lffsi_jax.pipeline import RunConfig
from lffsi_jax.pipeline._config import surface_settings
from lffsi_jax.structure import reconstruct_frame
from lffsi_jax.synth import Plate, SpeckleTexture


@pytest.fixture(scope="module", params=["rectangular", "hexagonal"])
def case(request, tmp_path_factory):
    kind = request.param
    d = tmp_path_factory.mktemp(f"one_road_{kind}")
    cam = crop(imperx_b6620(kind), 36, 28)
    save_camera(cam, d / "camera.toml")
    uv = view_grid(2.0)
    half = 0.45 * float(cam.object_pitch) * np.array([36, 28])
    g = np.stack(
        np.meshgrid(
            np.linspace(-half[0], half[0], 5),
            np.linspace(-half[1], half[1], 5),
            np.linspace(-12, 12, 7),
            indexing="ij",
        ),
        -1,
    ).reshape(-1, 3)
    xyz, uvs = np.repeat(g, len(uv), 0), np.tile(uv, (len(g), 1))
    st = np.asarray(
        jax.vmap(lambda p, q: project(cam, p, q))(
            jnp.asarray(xyz, jnp.float32), jnp.asarray(uvs, jnp.float32)
        )
    )
    model, report = fit_dlfc(xyz, uvs, st, order=3, z_order=5)
    save_calibration(
        d / "cal.npz",
        grid=model_grid(cam),
        dlfc=model,
        report=report,
        camera_toml=(d / "camera.toml").read_text(),
        inputs={"camera": d / "camera.toml"},
    )
    ml = float(cam.object_pitch)
    plate = Plate(8.0, SpeckleTexture(5 * ml, 9 * ml, seed=3), tilt_deg=10.0)
    img = 2000.0 * render_surface(cam, plate, jax.random.key(1), samples_per_pixel=4)
    tifffile.imwrite(d / "frame.tif", np.asarray(np.rint(img) + 10, np.uint16))
    return d


def test_lffsi_surface_and_lffsi_run_give_identical_points(case, capsys):
    assert (
        main(
            [
                "surface",
                str(case / "frame.tif"),
                "--calibration",
                str(case / "cal.npz"),
                "--out",
                str(case / "cli"),
                "--grid",
                "4",
            ]
        )
        == 0
    )
    cli = read_points_csv(case / "cli" / "frame" / "points.csv")
    cal = load_calibration(case / "cal.npz")
    run = surface_settings(
        RunConfig(), cal
    )  # what `lffsi run` builds from a config silent on [surface]
    pc = reconstruct_frame(
        tifffile.imread(case / "frame.tif"), cal, run, jax.random.fold_in(jax.random.key(0), 0)
    )
    v = np.asarray(pc.valid)
    # a plate at 8 mm: the check is only meaningful with a real point cloud on it
    assert v.sum() >= 10 and abs(np.median(np.asarray(pc.xyz)[v, 2]) - 8.0) < 0.5
    np.testing.assert_allclose(cli["xyz"], np.asarray(pc.xyz)[v], atol=1e-5)  # the CSV's 6 decimals
    np.testing.assert_allclose(cli["confidence"], np.asarray(pc.confidence)[v], rtol=1e-5)
    if (
        cal.grid.kind == "hexagonal"
    ):  # both resample hexagonal views at half pitch, t counted in rows
        assert run.bundle.resample_s == 2 and abs(run.bundle.aspect - np.sqrt(3) / 2) < 1e-6
