"""Recomposition of the per-frame results and the run's outputs: one xarray Dataset (NetCDF via
h5netcdf, coordinates mm and s), VTK PolyData surfaces (.vtp) and image-data flow (.vti)."""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import xarray as xr

from lffsi_jax.pipeline import _files as F
from lffsi_jax.pipeline import _stages as S


def _surface_grid(clouds, spacing: float):
    pts = np.concatenate([c["xyz"][c["valid"]] for c in clouds]) if clouds else np.zeros((0, 3))
    if pts.shape[0] < 3:
        return np.arange(-1.0, 1.0 + 1e-9, spacing), np.arange(-1.0, 1.0 + 1e-9, spacing)
    lo, hi = pts[:, :2].min(0), pts[:, :2].max(0)
    x0, y0 = np.ceil(lo / spacing) * spacing
    return np.arange(x0, hi[0] + 1e-9, spacing), np.arange(y0, hi[1] + 1e-9, spacing)


def recompose(cfg, out: Path, n: int, frame_rate: float) -> xr.Dataset:
    """Common coordinates for the surface and the flow; masking, surface velocity, envelope,
    time trace, dominant frequency, phase averages and (optionally) the continuity w."""
    from lffsi_jax import fsi

    dt = 1.0 / frame_rate
    clouds = [F.load_npz(out / "frames" / f"surface_{k:05d}.npz") for k in range(n)]
    flows = [F.load_npz(out / "pairs" / f"flow_{k:05d}.npz") for k in range(n - 1)]
    xs, ys = _surface_grid(clouds, cfg.surface.grid_mm)
    h = np.stack([S.grid_heights(c["xyz"], c["valid"], xs, ys) for c in clouds])
    curv = S.curvature(h, cfg.surface.grid_mm, cfg.surface.grid_mm)
    hv = np.asarray(fsi.surface_velocity(jnp.asarray(h), dt))
    lo, hi, mean = (np.asarray(a) for a in fsi.envelope(jnp.asarray(h)))
    cols = np.where(np.isfinite(h).any(axis=(0, 1)))[0]
    x_le, length = (float(xs[cols[0]]), float(xs[cols[-1]] - xs[cols[0]])) if cols.size else (0.0, 1.0)
    times = np.arange(n) * dt
    trace = np.asarray(fsi.time_trace(jnp.asarray(h), jnp.asarray(xs, jnp.float32), jnp.asarray(ys, jnp.float32),
                                      cfg.fsi.trace_x_over_l, x_le=x_le, length=length, y=cfg.fsi.trace_y_mm))
    ok = np.isfinite(trace)
    tr = np.where(ok, trace, np.nanmean(trace) if ok.any() else 0.0).astype(np.float32)
    f_dom = float(fsi.dominant_frequency(jnp.asarray(tr), dt)) if n >= 4 else float("nan")
    phase0 = float(fsi.phase_of(jnp.asarray(tr), jnp.asarray(times, jnp.float32), f_dom)) if n >= 4 else 0.0

    f0 = flows[0]
    x, y, z = f0["x"], f0["y"], f0["z"]
    vel = np.stack([f["velocity"] for f in flows]) * frame_rate  # mm/s
    vort = np.stack([f["vorticity"] for f in flows]) * frame_rate  # 1/s
    h_pair = 0.5 * (h[:-1] + h[1:])
    masked, fluid = [], []
    for p in range(n - 1):
        hq = fsi.height_at(jnp.asarray(h_pair[p]), jnp.asarray(xs, jnp.float32), jnp.asarray(ys, jnp.float32),
                           jnp.asarray(x), jnp.asarray(y))
        m, fl = fsi.mask_behind(jnp.asarray(vel[p]), jnp.asarray(z), hq)
        masked.append(np.asarray(m))
        fluid.append(np.asarray(fl))
    masked, fluid = np.stack(masked), np.stack(fluid)
    t_pair = times[:-1] + 0.5 * dt
    nb = cfg.fsi.phase_bins
    bins_f = np.asarray(fsi.phase_bins(jnp.asarray(times, jnp.float32), f_dom, nb, -phase0)) if np.isfinite(f_dom) else np.zeros(n, int)
    bins_p = np.asarray(fsi.phase_bins(jnp.asarray(t_pair, jnp.float32), f_dom, nb, -phase0)) if np.isfinite(f_dom) else np.zeros(n - 1, int)
    h_ph, _ = fsi.phase_average(jnp.asarray(h), jnp.asarray(bins_f), nb)
    v_ph, _ = fsi.phase_average(jnp.asarray(masked), jnp.asarray(bins_p), nb)

    pts = np.stack([c["xyz"] for c in clouds])
    dims = ("pair", "z", "y", "x")
    data = {
        "surface_height": (("frame", "ys", "xs"), h, {"units": "mm", "long_name": "surface z(x, y)"}),
        "surface_velocity": (("frame", "ys", "xs"), hv, {"units": "mm/s", "long_name": "dz/dt, central differences"}),
        "mean_curvature": (("frame", "ys", "xs"), curv["mean"], {"units": "1/mm"}),
        "gaussian_curvature": (("frame", "ys", "xs"), curv["gauss"], {"units": "1/mm^2"}),
        "max_principal_curvature": (("frame", "ys", "xs"), curv["k_max"],
                                    {"units": "1/mm", "long_name": "principal curvature of larger magnitude"}),
        "principal_curvature_1": (("frame", "ys", "xs"), curv["k1"], {"units": "1/mm", "long_name": "k1 >= k2"}),
        "principal_curvature_2": (("frame", "ys", "xs"), curv["k2"], {"units": "1/mm"}),
        "envelope_lower": (("ys", "xs"), lo, {"units": "mm"}),
        "envelope_upper": (("ys", "xs"), hi, {"units": "mm"}),
        "surface_mean": (("ys", "xs"), mean, {"units": "mm"}),
        "trace": (("frame",), trace, {"units": "mm", "long_name": f"surface z at x/L = {cfg.fsi.trace_x_over_l}"}),
        "surface_points": (("frame", "point", "component"), pts, {"units": "mm"}),
        "surface_point_valid": (("frame", "point"), np.stack([c["valid"] for c in clouds]).astype(np.int8)),
        "surface_point_residual": (("frame", "point"), np.stack([c["residual"] for c in clouds]), {"units": "lenslets"}),
        "surface_point_confidence": (("frame", "point"), np.stack([c["confidence"] for c in clouds])),
        "surface_height_phase": (("phase_bin", "ys", "xs"), np.asarray(h_ph), {"units": "mm"}),
        "fluid": (dims, fluid.astype(np.int8), {"long_name": "1 in front of the surface, 0 masked"}),
        "valid": (dims, np.stack([f["valid"] for f in flows]).astype(np.int8)),
        "snr": (dims, np.stack([f["snr"] for f in flows])),
        "vorticity": ((*dims, "component"), vort, {"units": "1/s"}),
    }
    for i, c in enumerate("uvw"):
        data[c] = (dims, masked[..., i], {"units": "mm/s", "long_name": f"{c} (NaN behind the surface)"})
        data[f"{c}_phase"] = (("phase_bin", "z", "y", "x"), np.asarray(v_ph)[..., i], {"units": "mm/s"})
    if cfg.fsi.continuity:
        wc = np.stack([np.asarray(fsi.continuity_w(jnp.asarray(np.nan_to_num(vel[p, ..., 0])), float(x[1] - x[0]),
                                                    float(z[1] - z[0]))) for p in range(n - 1)])
        data["w_continuity"] = (dims, np.where(fluid, wc, np.nan), {"units": "mm/s", "long_name": "−∫ ∂u/∂x dz"})
    coords = {
        "frame": np.arange(n), "time": ("frame", times, {"units": "s"}),
        "pair": np.arange(n - 1), "pair_time": ("pair", t_pair, {"units": "s"}),
        "xs": ("xs", xs, {"units": "mm", "long_name": "surface grid x"}),
        "ys": ("ys", ys, {"units": "mm", "long_name": "surface grid y"}),
        "x": ("x", x, {"units": "mm"}), "y": ("y", y, {"units": "mm"}), "z": ("z", z, {"units": "mm"}),
        "component": ["x", "y", "z"], "phase_bin": np.arange(nb),
        "frame_phase_bin": ("frame", bins_f.astype(np.int32)), "pair_phase_bin": ("pair", bins_p.astype(np.int32)),
    }
    return xr.Dataset(data, coords=coords, attrs={
        "frame_rate_hz": frame_rate, "dominant_frequency_hz": f_dom, "phase0_cycles": phase0,
        "trace_x_mm": x_le + cfg.fsi.trace_x_over_l * length})


def write_vtk(ds: xr.Dataset, folder: Path) -> list[Path]:
    """``surface_NNNNN.vtp`` (PolyData: height, curvature, surface velocity) and
    ``flow_NNNNN.vti`` (image data: velocity, vorticity, fluid) for ParaView."""
    import pyvista as pv

    written = []
    xs, ys = ds.xs.values, ds.ys.values
    gx, gy = np.meshgrid(xs, ys)
    for k in ds.frame.values:
        h = ds.surface_height.values[k]
        ok = np.isfinite(h)
        poly = pv.PolyData(np.column_stack([gx[ok], gy[ok], h[ok]]).astype(np.float64))
        if ok.sum() >= 3:
            poly = poly.delaunay_2d()
        for name in ("mean_curvature", "gaussian_curvature", "max_principal_curvature", "surface_velocity"):
            poly.point_data[name] = ds[name].values[k][ok]
        written.append(F.atomic(folder / f"surface_{k:05d}.vtp", lambda t, poly=poly: poly.save(t)))
    x, y, z = ds.x.values, ds.y.values, ds.z.values
    sp = tuple(float(a[1] - a[0]) if a.size > 1 else 1.0 for a in (x, y, z))
    for p in ds.pair.values:
        img = pv.ImageData(dimensions=(x.size, y.size, z.size), spacing=sp, origin=(float(x[0]), float(y[0]), float(z[0])))
        vel = np.stack([ds[c].values[p] for c in "uvw"], -1)
        img.point_data["velocity"] = vel.reshape(-1, 3)  # (z, y, x) C order: x fastest, as VTK
        img.point_data["vorticity"] = ds.vorticity.values[p].reshape(-1, 3)
        img.point_data["fluid"] = ds.fluid.values[p].reshape(-1).astype(np.uint8)
        written.append(F.atomic(folder / f"flow_{p:05d}.vti", lambda t, img=img: img.save(t)))
    return written


def recompose_and_write(cfg, config_text: str, out: Path, inp, camera, n: int, checksums: dict, *, quiet: bool,
                        ideal=None) -> dict:
    """Recompose, score against the truth (``ideal``: see ``_report.accuracy``) and write every output."""
    from lffsi_jax import __version__
    from lffsi_jax.pipeline._report import accuracy, write_report

    ds = recompose(cfg, out, n, float(inp.frame_rate_hz))
    pod = F.load_npz(out / "separation" / "pod.npz")
    ds["pod_sigma"] = (("mode",), pod["sigma"])
    ds["pod_energy"] = (("mode",), pod["energy"])
    summary = accuracy(ds, inp, out, camera, int(pod["k"]), ideal=ideal)
    ds.attrs.update({"config": config_text, "software": f"lffsi_jax {__version__}",
                     "input_sha256": json.dumps(checksums, sort_keys=True), "pod_modes": int(pod["k"]),
                     "accuracy": json.dumps(summary, sort_keys=True)})
    path = F.atomic(out / "results.nc", lambda t: ds.to_netcdf(t, engine="h5netcdf"))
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
