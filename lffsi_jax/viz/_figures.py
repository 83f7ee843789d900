"""Figures of a run: matplotlib (Agg) 2D — POD spectrum, depth error, u/U cross-section, time
trace — and pyvista off-screen 3D — surface coloured by curvature with velocity isosurfaces.
If VTK cannot render off-screen here, the 3D figure is skipped with one log line."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.io._atomic import atomic_write as atomic


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    atomic(path, lambda t: fig.savefig(t, format="png", dpi=110))
    _plt().close(fig)
    return path


def pod_spectrum(sigma: NumArray, k: int, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    ax.semilogy(np.arange(1, sigma.size + 1), np.maximum(sigma, 1e-30), ".-")
    ax.axvline(k + 0.5, color="C3", ls="--", label=f"surface | particles (K = {k})")
    ax.set(xlabel="POD mode", ylabel="singular value σ")
    ax.legend(frameon=False)
    fig.tight_layout()
    return _save(fig, path)


def depth_error(z_true: NumArray, err_mm: NumArray, object_pitch: float, path: Path) -> Path:
    """Depth error (microlenses) against true depth (mm), one dot per surface point."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    ax.plot(z_true, err_mm / object_pitch, ".", ms=2, alpha=0.5)
    ax.axhline(0, color="k", lw=0.6)
    ax.set(xlabel="true depth z (mm)", ylabel="depth error (microlenses)")
    fig.tight_layout()
    return _save(fig, path)


def cross_section(ds, path: Path, pair: int = 0) -> Path:
    """u/U in the y = 0 plane (x–z), U = the largest |u| of the pair; surface height overlaid."""
    plt = _plt()
    iy = int(np.argmin(np.abs(ds.y.values)))
    u = ds.u.values[pair][:, iy, :]
    big = np.nanmax(np.abs(u)) if np.isfinite(u).any() else 1.0
    fig, ax = plt.subplots(figsize=(5, 3.4))
    m = ax.pcolormesh(
        ds.x.values, ds.z.values, u / (big or 1.0), cmap="RdBu_r", vmin=-1, vmax=1, shading="auto"
    )
    jy = int(np.argmin(np.abs(ds.ys.values)))
    ax.plot(
        ds.xs.values,
        0.5 * (ds.surface_height.values[pair, jy] + ds.surface_height.values[pair + 1, jy]),
        "k-",
        lw=1.5,
        label="surface",
    )
    ax.set(
        xlabel="x (mm)",
        ylabel="z (mm)",
        title=f"u/U at y = {ds.y.values[iy]:.2f} mm, U = {big:.3g} mm/s",
    )
    fig.colorbar(m, ax=ax)
    ax.legend(frameon=False, loc="upper right")
    fig.tight_layout()
    return _save(fig, path)


def time_trace(ds, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    ax.plot(ds.time.values, ds.trace.values, "o-")
    ax.set(
        xlabel="t (s)",
        ylabel="surface z (mm)",
        title=f"x = {ds.attrs['trace_x_mm']:.2f} mm, f = "
        f"{ds.attrs['dominant_frequency_hz']:.2f} Hz",
    )
    fig.tight_layout()
    return _save(fig, path)


def surface_3d(ds, path: Path, frame: int = 0, quiet: bool = False) -> Path | None:
    """pyvista off-screen: surface coloured by mean curvature + |velocity| isosurfaces."""
    try:
        import pyvista as pv

        pv.OFF_SCREEN = True
        gx, gy = np.meshgrid(ds.xs.values, ds.ys.values)
        h = ds.surface_height.values[frame]
        ok = np.isfinite(h)
        pl = pv.Plotter(off_screen=True, window_size=(640, 480))
        if ok.sum() >= 3:
            surf = pv.PolyData(np.column_stack([gx[ok], gy[ok], h[ok]])).delaunay_2d()
            surf.point_data["mean curvature (1/mm)"] = np.nan_to_num(
                ds.mean_curvature.values[frame][ok]
            )
            pl.add_mesh(surf, scalars="mean curvature (1/mm)", cmap="coolwarm")
        if ds.pair.size:
            x, y, z = ds.x.values, ds.y.values, ds.z.values
            img = pv.ImageData(
                dimensions=(x.size, y.size, z.size),
                spacing=tuple(float(a[1] - a[0]) if a.size > 1 else 1.0 for a in (x, y, z)),
                origin=(float(x[0]), float(y[0]), float(z[0])),
            )
            speed = np.sqrt(
                sum(np.nan_to_num(ds[c].values[min(frame, ds.pair.size - 1)]) ** 2 for c in "uvw")
            )
            img.point_data["speed"] = speed.reshape(-1)
            if speed.max() > 0:
                iso = img.contour([0.5 * float(speed.max())], scalars="speed")
                if iso.n_points:
                    pl.add_mesh(iso, color="gold", opacity=0.6)
        pl.add_axes()
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic(path, lambda t: pl.screenshot(t))
        pl.close()
        return path
    except Exception as err:  # no OpenGL/OSMesa context on this machine
        if not quiet:
            print(
                "[lffsi run] 3D figure skipped: VTK off-screen rendering failed here "
                f"({type(err).__name__}: {err})"
            )
        return None


def run_figures(ds, folder: Path, *, truth=None, quiet: bool = False) -> list[Path]:
    """All figures of a run's Dataset into ``folder``; returns the PNGs written."""
    folder = Path(folder)
    figs = [
        pod_spectrum(
            ds.pod_sigma.values, int(ds.attrs.get("pod_modes", 1)), folder / "pod_spectrum.png"
        )
    ]
    if truth is not None and Path(truth).is_file():
        import xarray as xr
        from scipy.interpolate import RegularGridInterpolator

        with xr.open_dataset(truth, engine="h5netcdf") as t:
            zt, err = [], []
            for k in ds.frame.values:
                p = ds.surface_points.values[k][ds.surface_point_valid.values[k].astype(bool)]
                f = RegularGridInterpolator(
                    (t.y.values, t.x.values),
                    t.surface_height.values[k].astype(float),
                    bounds_error=False,
                    fill_value=np.nan,
                )
                z = f(p[:, [1, 0]]) if p.size else np.zeros(0)
                zt.append(z)
                err.append(p[:, 2] - z if p.size else np.zeros(0))
            ml = 0.077 / 0.5
            if "accuracy" in ds.attrs:
                import json

                ml = json.loads(ds.attrs["accuracy"]).get("object_pitch_mm", ml)
            figs.append(
                depth_error(np.concatenate(zt), np.concatenate(err), ml, folder / "depth_error.png")
            )
    if ds.pair.size:
        figs.append(cross_section(ds, folder / "u_cross_section.png"))
    figs.append(time_trace(ds, folder / "time_trace.png"))
    p3 = surface_3d(ds, folder / "surface_3d.png", quiet=quiet)
    return figs + ([p3] if p3 is not None else [])
