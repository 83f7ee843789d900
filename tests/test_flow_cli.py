"""``lffsi flow`` on a tiny case: outputs (NetCDF + VTK), recovered uniform displacement, and
clear errors for bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _helpers import FLOW_ARGS

from lffsi_jax.cli.main import main
from lffsi_jax.flow import RayProjector, particle_views
from lffsi_jax.io.camera_file import save_camera
from lffsi_jax.optics import crop, imperx_b6620

CAM = crop(imperx_b6620(), 40, 40)
U = np.array([-4.0, 0.0, 4.0], np.float32)
UV = np.stack(np.meshgrid(U, U, indexing="xy"), -1).reshape(-1, 2)
SHIFT = np.array([0.3, -0.2, 0.0], np.float32)  # mm/frame


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    d = tmp_path_factory.mktemp("flow")
    save_camera(CAM, d / "camera.toml")
    box = jnp.array([[-2.2, 2.2], [-2.2, 2.2], [-1.2, 1.2]])
    pos = (
        box[None, :, 0]
        + jax.random.uniform(jax.random.key(3), (500, 3)) * (box[:, 1] - box[:, 0])[None]
    )
    frames = [
        particle_views(RayProjector(CAM), UV, (40, 40), pos + f * SHIFT[None]) for f in range(2)
    ]
    np.save(d / "views.npy", np.stack([np.asarray(f) for f in frames]))
    return d


@pytest.mark.slow  # ~35 s: compiling correlate.piv3d dominates
def test_cli_flow_tiny_case(case, capsys):
    import pyvista as pv
    import xarray as xr

    out = case / "out"
    rc = main(
        [
            "flow",
            str(case / "views.npy"),
            "--camera",
            str(case / "camera.toml"),
            "--out",
            str(out),
            "--frame-rate",
            "50",
            "--save-volumes",
            *FLOW_ARGS,
        ]
    )
    assert rc == 0, capsys.readouterr().err
    ds = xr.open_dataset(out / "flow.nc")
    assert ds["u"].shape == (1, 2, 3, 3) and ds["x"].attrs["units"] == "mm"
    # uniform in-plane shift of 3 and 2 voxels: MART + one 16³ pass recover it to a small fraction
    # of a voxel in the centre (0.1 mm voxels; demand 0.03 mm, ~1/3 voxel, incl. peak-locking)
    c = dict(pair=0, x=1, y=1, z=0)
    np.testing.assert_allclose([float(ds["u"][c]), float(ds["v"][c])], SHIFT[:2], atol=0.03)
    np.testing.assert_allclose(float(ds["u_physical"][c]), 50 * float(ds["u"][c]), rtol=1e-6)
    grid = pv.read(out / "flow_pair_0000.vti")
    np.testing.assert_allclose(
        grid.point_data["velocity"][:, 0], ds["u"][0].values.ravel(), rtol=1e-6
    )
    vol = xr.open_dataset(out / "volumes.nc")["intensity"]
    assert vol.shape == (2, 24, 32, 32) and float(vol.min()) >= 0.0
    ds.close()


def test_cli_flow_bad_inputs(case, capsys, tmp_path):
    cam = ["--camera", str(case / "camera.toml"), "--out", str(tmp_path / "o")]
    assert main(["flow", str(tmp_path / "missing.npy"), *cam, *FLOW_ARGS]) == 1
    assert "no such file" in capsys.readouterr().err
    views = np.load(case / "views.npy")
    np.save(tmp_path / "empty.npy", np.stack([views[0], np.zeros_like(views[1])]))
    assert main(["flow", str(tmp_path / "empty.npy"), *cam, *FLOW_ARGS]) == 1
    assert "empty particle image" in capsys.readouterr().err
    folder = tmp_path / "frames"
    folder.mkdir()
    np.save(folder / "f0.npy", views[0])
    np.save(folder / "f1.npy", views[1][:, :30])
    assert main(["flow", str(folder), *cam, *FLOW_ARGS]) == 1
    assert "differs from" in capsys.readouterr().err
    far = FLOW_ARGS.copy()
    far[1:3] = ["20", "23"]
    assert main(["flow", str(case / "views.npy"), *cam, *far]) == 1
    assert "does not cover the requested volume" in capsys.readouterr().err
    np.save(tmp_path / "one.npy", views[:1])
    assert main(["flow", str(tmp_path / "one.npy"), *cam, *FLOW_ARGS]) == 1
    assert "at least two frames" in capsys.readouterr().err
