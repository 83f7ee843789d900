"""The run's outputs from its per-item results: ``fsi.recompose`` → ``results.nc`` (xarray,
h5netcdf; coordinates mm and s), ``vtk/surface_NNNNN.vtp`` (PolyData) and ``vtk/flow_NNNNN.vti``
(image data) for ParaView, ``figures/``, ``report.md``."""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import xarray as xr

from lffsi_jax.pipeline import _files as F
from lffsi_jax.pipeline._store import ItemStore


def surfaces_of(store: ItemStore, n: int) -> list:
    """The ``structure.PointCloud`` of every frame, read back from the store."""
    from lffsi_jax.structure import PointCloud

    counts = tuple(store.attrs("surface").get("counts", ()))
    out = []
    for k in range(n):
        a = store.read("surface", k)
        out.append(
            PointCloud(
                jnp.asarray(a["xyz"]),
                jnp.asarray(a["residual"]),
                jnp.asarray(a["confidence"]),
                jnp.asarray(a["sigma"]),
                jnp.asarray(a["valid"].astype(bool)),
                jnp.asarray(a["st"]),
                jnp.asarray(a["slope"]),
                jnp.asarray(a["inlier_fraction"]),
                counts,
            )
        )
    return out


def flow_of(store: ItemStore, n: int, settings):
    """The ``flow.FlowSeries`` of every pair, read back from the store."""
    from lffsi_jax.flow import FlowSeries, VectorField

    c = store.coords("pair", "xyz")
    fields = []
    for k in range(n - 1):
        a = store.read("pair", k)
        fields.append(
            VectorField(
                jnp.asarray(c["x"], jnp.float32),
                jnp.asarray(c["y"], jnp.float32),
                jnp.asarray(c["z"], jnp.float32),
                jnp.asarray(a["velocity"]),
                jnp.asarray(a["snr"]),
                jnp.asarray(a["valid"].astype(bool)),
            )
        )
    return FlowSeries(fields, settings.grid(), settings)


def write_vtk(ds: xr.Dataset, folder: Path) -> list[Path]:
    """``surface_NNNNN.vtp`` (PolyData: height, curvature, surface velocity) and
    ``flow_NNNNN.vti`` (image data: velocity, vorticity, fluid) for ParaView."""
    from lffsi_jax.io.fields import write_vti
    from lffsi_jax.io.pointcloud import write_height_vtp

    written = []
    names = ("mean_curvature", "gaussian_curvature", "max_principal_curvature", "surface_velocity")
    for k in ds.frame.values:
        written.append(
            write_height_vtp(
                folder / f"surface_{k:05d}.vtp",
                ds.xs.values,
                ds.ys.values,
                ds.surface_height.values[k],
                {n: ds[n].values[k] for n in names},
            )
        )
    for p in ds.pair.values:
        vel = np.stack([ds[c].values[p] for c in "uvw"], -1)
        written.append(
            write_vti(
                folder / f"flow_{p:05d}.vti",
                ds.x.values,
                ds.y.values,
                ds.z.values,
                {
                    "velocity": vel,
                    "vorticity": ds.vorticity.values[p],
                    "fluid": ds.fluid.values[p].astype(np.uint8),
                },
            )
        )
    return written


def recompose_and_write(
    cfg,
    config_text: str,
    out: Path,
    inp,
    store: ItemStore,
    n: int,
    checksums: dict,
    flow_settings,
    *,
    quiet: bool,
) -> dict:
    """Recompose, score against the truth (``_report.accuracy``) and write every output."""
    from lffsi_jax._version import __version__
    from lffsi_jax.flow import ideal_field
    from lffsi_jax.fsi import recompose
    from lffsi_jax.io.camera_file import load_camera
    from lffsi_jax.pipeline._config import recompose_settings
    from lffsi_jax.pipeline._report import accuracy, write_report

    ds = recompose(
        surfaces_of(store, n),
        flow_of(store, n, flow_settings),
        recompose_settings(cfg),
        float(inp.frame_rate_hz),
    )
    pod = F.load_npz(out / "separation" / "pod.npz")
    ds["pod_sigma"] = (("mode",), pod["sigma"])
    ds["pod_energy"] = (("mode",), pod["energy"])
    summary = accuracy(
        ds,
        inp,
        out,
        load_camera(inp.camera),
        int(pod["k"]),
        ideal=lambda a, b: np.asarray(ideal_field(a, b, flow_settings).velocity),
    )
    ds.attrs.update(
        {
            "config": config_text,
            "software": f"lffsi_jax {__version__}",
            "input_sha256": json.dumps(checksums, sort_keys=True),
            "pod_modes": int(pod["k"]),
            "accuracy": json.dumps(summary, sort_keys=True),
        }
    )
    from lffsi_jax.io.fields import write_netcdf

    if cfg.tracking.enabled:  # the tracks and their bins beside the PIV field
        from lffsi_jax.io.tracks import add_tracks, read_tracks

        ds = add_tracks(ds, *read_tracks(out / "tracks.nc"))
    path = write_netcdf(out / "results.nc", ds)
    if cfg.output.vtk:
        write_vtk(ds, out / "vtk")
    figures = []
    if cfg.output.figures:
        from lffsi_jax.viz import run_figures

        figures = run_figures(ds, out / "figures", truth=inp.truth, quiet=quiet)
    write_report(out / "report.md", ds, summary, figures)
    return {"out": out, "dataset": path, "summary": summary, "figures": figures}


def finished_result(out: Path) -> dict:
    """The result of a run whose outputs are all written (``recompose_and_write``'s return
    value, read back: the accuracy summary from ``results.nc``)."""
    path = out / "results.nc"
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        summary = json.loads(ds.attrs.get("accuracy", "{}"))
    figures = sorted((out / "figures").glob("*.png")) if (out / "figures").is_dir() else []
    return {"out": out, "dataset": path, "summary": summary, "figures": figures}
