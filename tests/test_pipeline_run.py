"""``lffsi run`` end to end on a tiny synthetic case: outputs against the run's arrays and the
truth, kill-and-resume gives identical results without recomputing finished items, and Dask
workers (one of them killed mid-task) give the same results as the synchronous path."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from lffsi_jax.pipeline import load_run_config, run_pipeline

# one xdist worker runs this module (``--dist loadgroup``): the ``tiny`` run is made once
pytestmark = pytest.mark.xdist_group("pipeline_run")

# A case whose numbers mean something (measured: surface RMS 0.197 mm against 0.328 mm for a flat
# plane at the mean depth; u error RMS 0.119 against 0.427 mm/frame for a zero field, ideal
# solution's std 0.019; POD particle q* 0.41 against 0.17 unseparated): a tilted static plate
# behind particles in the through-flow of a large vortex ring (≈ 0.42 mm/frame along x), a
# 5-depth dot target at the default pitch (a finer target at 2 rays/px calibrated to 0.29
# lenslets and made every surface meaningless), voxels finer than the object-space lenslet.
SYNTH = """
[camera]
preset = "imperx_b6620"
crop = [40, 32]
[sequence]
n_frames = 5
frame_rate_hz = 100.0
seed = 0
[particles]
density_ppm = 0.06
volume_mm = [[-3.6, 3.6], [-2.9, 2.9], [-2.5, 2.5]]
rays = 32
kernel = "gaussian"
[flow]
radius_mm = 6.0
core_mm = 2.5
circulation_mm2 = 4.0
[surface]
motion = "static"
z_mm = 9.0
tilt_deg = 20.0
samples_per_pixel = 2
counts = 1000.0
[target]
depths_mm = [-12.0, -6.0, 0.0, 6.0, 12.0]
samples_per_pixel = 4
"""

RUN = """
[input]
synthetic = "synth.toml"
[calibration]
uv_radius = 3.0
[views]
uv_radius = 2.0
[flow]
volume_mm = [-2.4, 2.4, -1.8, 1.8, -2.0, 2.0]
voxel_mm = 0.15
iterations = 4
geometry_tol_px = 0.5  # the 5-depth calibration is less affine per slice
windows = [12]
overlaps = [6]
[fsi]
continuity = true
[compute]
scheduler = "synchronous"
[output]
dir = "out"
figures = {figures}
"""


def _config(folder: Path, figures: bool = False):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "synth.toml").write_text(SYNTH)
    (folder / "run.toml").write_text(RUN.format(figures=str(figures).lower()))
    return load_run_config(folder / "run.toml")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiny_run")
    cfg, base, text = _config(folder, figures=True)
    res = run_pipeline(cfg, base, text, out=folder / "out", quiet=True)
    return folder, res


def test_end_to_end_summary_and_figures(tiny):
    folder, res = tiny
    s = res["summary"]
    # each result against its trivial answer, at margins set by the measured values (top of file)
    assert s["surface_points"] > 10 and s["surface_rms_mm"] < 0.75 * s["surface_flat_rms_mm"]
    assert (
        s["u_rms_mm_per_frame"] < 0.5 * s["u_zero_rms_mm_per_frame"]
        and s["u_std_mm_per_frame"] < 0.15
    )
    assert s["ideal_pairs"] == 4 and s["ideal_u_std_mm_per_frame"] < s["u_std_mm_per_frame"]
    assert (
        s["pod_q_star"] > s["pod_q_star_unseparated"] + 0.1
        and s["pod_ssim"] > s["pod_ssim_unseparated"] + 0.2
    )
    pngs = {p.name for p in (folder / "out" / "figures").glob("*.png")}
    assert {"pod_spectrum.png", "depth_error.png", "u_cross_section.png", "time_trace.png"} <= pngs
    for p in (folder / "out" / "figures").glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| surface depth error std |" in (folder / "out" / "report.md").read_text()


def test_netcdf_zarr_and_vtk_match_the_run_arrays(tiny):
    import pyvista as pv

    folder, res = tiny
    out = folder / "out"
    with xr.open_dataset(res["dataset"], engine="h5netcdf") as ds:
        ds = ds.load()
    assert ds.x.attrs["units"] == "mm" and ds.time.attrs["units"] == "s"
    assert json.loads(ds.attrs["input_sha256"])["camera"] and ds.attrs["software"].startswith(
        "lffsi_jax"
    )
    assert "[flow]" in ds.attrs["config"]
    # the per-item store opens with xarray, one group per stage, every item done
    pairs = xr.open_zarr(out / "results.zarr", group="pair").load()
    frames = xr.open_zarr(out / "results.zarr", group="surface").load()
    assert (
        pairs.done.values.all()
        and frames.done.values.all()
        and pairs.velocity.dims == ("pair", "z", "y", "x", "component")
    )
    # flow vectors: the per-pair PIV results ×frame rate, NaN exactly where masked behind the
    # surface
    fluid = ds.fluid.values[0].astype(bool)
    np.testing.assert_allclose(
        ds.u.values[0][fluid], 100.0 * pairs.velocity.values[0][..., 0][fluid], rtol=1e-6
    )
    np.testing.assert_allclose(ds.x.values, pairs.x.values, atol=1e-6)
    assert np.all(np.isnan(ds.u.values[0][~fluid]))
    z = ds.z.values[:, None, None]
    h = 0.5 * (ds.surface_height.values[0] + ds.surface_height.values[1])
    assert not np.any(
        fluid & (z > np.nanmin(h)) & (z > np.nanmax(h))
    )  # nothing kept beyond the surface
    # surface points: as triangulated for frame 2
    np.testing.assert_array_equal(ds.surface_points.values[2], frames.xyz.values[2])
    # VTK image data: same velocity (x fastest) and vorticity
    img = pv.read(out / "vtk" / "flow_00001.vti")
    assert img.dimensions == (ds.x.size, ds.y.size, ds.z.size)
    vel = np.stack([ds[c].values[1] for c in "uvw"], -1).reshape(-1, 3)
    np.testing.assert_array_equal(np.asarray(img.point_data["velocity"]), vel)
    np.testing.assert_allclose(
        img.points[1], [ds.x.values[1], ds.y.values[0], ds.z.values[0]], atol=1e-5
    )
    # VTK PolyData surface: points are the finite height-map nodes, with curvature arrays
    poly = pv.read(out / "vtk" / "surface_00001.vtp")
    hh = ds.surface_height.values[1]
    ok = np.isfinite(hh)
    gx, gy = np.meshgrid(ds.xs.values, ds.ys.values)
    np.testing.assert_allclose(
        np.asarray(poly.points), np.column_stack([gx[ok], gy[ok], hh[ok]]), atol=1e-5
    )
    np.testing.assert_allclose(
        np.asarray(poly.point_data["mean_curvature"]), ds.mean_curvature.values[1][ok]
    )


def _snapshot(path: Path) -> dict:
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        return {k: ds[k].values.copy() for k in ds.data_vars} | {"attrs": dict(ds.attrs)}


def _assert_same_results(a_path: Path, b_path: Path) -> None:
    a, b = _snapshot(a_path), _snapshot(b_path)
    assert a.keys() == b.keys()
    for k in a:
        if k == "attrs":
            assert a[k] == b[k]
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # bit-identical (NaN-equal)


def _copy_inputs(src: Path, dst: Path, *extra: str) -> None:
    """The data set and any finished ``extra`` stage outputs (with their completion markers)."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("data", *extra):
        (shutil.copytree if (src / name).is_dir() else shutil.copy)(src / name, dst / name)
        marker = src / f".{name}.done"
        if marker.exists():
            shutil.copy(marker, dst / marker.name)


def test_kill_and_resume_gives_identical_outputs(tiny, tmp_path):
    from lffsi_jax.pipeline._store import ItemStore

    folder, res = tiny
    cfg, base, text = load_run_config(folder / "run.toml")
    out = tmp_path / "resumed"
    # the finished calibration and separation of ``tiny`` (as the Dask test): resuming must
    # keep them and the surface frames the interrupted run finished
    _copy_inputs(folder / "out", out, "calibration.npz", "separation")

    def interrupt_at_surface_2(stage, index):
        if stage == "surface" and index == 2:
            raise KeyboardInterrupt("simulated Ctrl-C during surface frame 2")

    with pytest.raises(KeyboardInterrupt):
        run_pipeline(cfg, base, text, out=out, quiet=True, hook=interrupt_at_surface_2)
    store = ItemStore(out / "results.zarr")
    assert store.done("surface").tolist() == [
        True,
        True,
        False,
        False,
        False,
    ]  # frame 2 lost, 0 and 1 kept
    assert not store.done("volume").any() and not (out / "results.nc").exists()
    mtimes = {
        p: p.stat().st_mtime_ns
        for p in [
            out / "calibration.npz",
            out / "separation" / "particles.tif",
            *(out / "results.zarr" / "surface" / "xyz" / "c").rglob("*"),
        ]
        if p.is_file()
    }
    run_pipeline(cfg, base, text, out=out, quiet=True)
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes  # finished work was not recomputed
    _assert_same_results(res["dataset"], out / "results.nc")
    # a re-run with nothing to do recomputes nothing: the store and the outputs untouched,
    # the same summary returned (read back from results.nc)
    finished = [p for p in (out / "results.zarr").rglob("*") if p.is_file()]
    finished += [*(out / "vtk").iterdir(), out / "results.nc", out / "report.md"]
    before = {p: p.stat().st_mtime_ns for p in finished}
    again = run_pipeline(cfg, base, text, out=out, quiet=True)
    assert {p: p.stat().st_mtime_ns for p in before} == before
    assert again["summary"] == json.loads(_snapshot(out / "results.nc")["attrs"]["accuracy"])


def kill_first_volume_worker(stage, index):
    """Dask fault injection: the worker running volume 1 dies (once, marked by a file)."""
    import os

    flag = Path(os.environ["LFFSI_TEST_KILL_FLAG"])
    if stage == "volume" and index == 1 and not flag.exists():
        flag.write_text("killed")
        os._exit(1)


def test_dask_workers_give_the_synchronous_results_and_survive_a_killed_worker(
    tiny, tmp_path, monkeypatch
):
    folder, res = tiny
    cfg, base, text = load_run_config(folder / "run.toml")
    out = tmp_path / "dask"
    _copy_inputs(folder / "out", out, "calibration.npz", "separation")
    flag = tmp_path / "killed"
    monkeypatch.setenv("LFFSI_TEST_KILL_FLAG", str(flag))  # inherited by the worker processes
    monkeypatch.setenv(
        "PYTHONPATH",
        os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]),
    )
    run_pipeline(
        cfg,
        base,
        text,
        out=out,
        quiet=True,
        scheduler="local",
        workers=2,
        hook=kill_first_volume_worker,
    )
    assert flag.read_text() == "killed"  # a worker did die mid-task, and its task was rerun
    _assert_same_results(res["dataset"], out / "results.nc")


def test_surface_cli_names_one_folder_per_page_of_a_multipage_tiff(tiny, tmp_path, capsys):
    """``lffsi surface`` on the multi-page ``separation/surface.tif``: one folder ``surface_<page>``
    per page, each holding exactly what the same page gives as a single-image TIFF."""
    import tifffile

    from lffsi_jax.cli.main import main

    folder, _ = tiny
    out = folder / "out"
    stack = out / "separation" / "surface.tif"
    pages = tifffile.imread(stack)
    assert pages.ndim == 3 and pages.shape[0] == 5
    singles = tmp_path / "singles"
    singles.mkdir()
    for k, page in enumerate(pages):
        tifffile.imwrite(singles / f"surface_{k:05d}.tif", page)
    # the run's views, windows, dark and white ([views] uv_radius 2, the default windows): the
    # same static settings and inputs, so the views and the bundling reuse the run's
    # compilations; a coarse fitted surface
    opts = ["--calibration", str(out / "calibration.npz"), "--snr", "1.5", "--uv-radius", "2"]
    opts += ["--grid", "4", "--dark", str(out / "data" / "dark.tif")]
    opts += ["--white", str(out / "data" / "white.tif")]
    assert main(["surface", str(stack), "--out", str(tmp_path / "a"), *opts]) == 0
    assert main(["surface", str(singles), "--out", str(tmp_path / "b"), *opts]) == 0
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert (
        names
        == [f"surface_{k:05d}" for k in range(5)]
        == sorted(p.name for p in (tmp_path / "b").iterdir())
    )
    for name in names:  # same pixels, same RANSAC key (frame index) → identical point clouds
        assert (tmp_path / "a" / name / "points.csv").read_text() == (
            tmp_path / "b" / name / "points.csv"
        ).read_text()
    # a page folder and a single-image file of the same name collide: a clear error, exit 1
    capsys.readouterr()
    rc = main(
        [
            "surface",
            str(stack),
            str(singles / "surface_00001.tif"),
            "--out",
            str(tmp_path / "c"),
            *opts,
        ]
    )
    assert rc == 1 and "surface_00001" in capsys.readouterr().err and not (tmp_path / "c").exists()
