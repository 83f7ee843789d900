"""Vector fields and volumes on disk, all written atomically: NetCDF (xarray, h5netcdf) and
VTK image data (``.vti``, for ParaView) — one writer for ``lffsi flow`` and ``lffsi run``.

VTK arrays are point data in C order (z, y, x), so x varies fastest, as VTK expects.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.io._atomic import atomic_write


def write_netcdf(path: str | Path, ds) -> Path:
    """Write an xarray Dataset to ``path`` (NetCDF-4 via h5netcdf)."""
    return atomic_write(path, lambda tmp: ds.to_netcdf(tmp, engine="h5netcdf"))


def write_vti(path: str | Path, x, y, z, point_data: dict[str, NumArray]) -> Path:
    """Image data on the uniform grid ``x`` (nx,), ``y`` (ny,), ``z`` (nz,) mm with point data
    arrays of shape (nz, ny, nx) or (nz, ny, nx, 3)."""
    import pyvista as pv

    x, y, z = (np.asarray(a, float) for a in (x, y, z))
    spacing = tuple(float(a[1] - a[0]) if a.size > 1 else 1.0 for a in (x, y, z))
    img = pv.ImageData(
        dimensions=(x.size, y.size, z.size), spacing=spacing, origin=(x[0], y[0], z[0])
    )
    for name, a in point_data.items():
        a = np.asarray(a)
        if a.shape[:3] != (z.size, y.size, x.size):
            raise ValueError(
                f"{path}: point data {name!r} has shape {a.shape}, expected "
                f"({z.size}, {y.size}, {x.size}[, 3])"
            )
        img.point_data[name] = a.reshape(z.size * y.size * x.size, -1).squeeze()
    return atomic_write(path, lambda tmp: img.save(tmp), suffix=".vti")


def write_flow(out: str | Path, ds, *, vtk: bool = True, volumes=None) -> list[Path]:
    """``out/flow.nc`` (the Dataset of ``FlowSeries.to_xarray``), ``out/flow_pair_NNNN.vti`` per
    pair (velocity, vorticity, valid) with ``vtk``, and ``out/volumes.nc`` (a volumes Dataset)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [write_netcdf(out / "flow.nc", ds)]
    if vtk:
        for p in ds.pair.values:
            vel = np.stack([ds[c].values[p] for c in "uvw"], -1)
            written.append(
                write_vti(
                    out / f"flow_pair_{int(p):04d}.vti",
                    ds.x.values,
                    ds.y.values,
                    ds.z.values,
                    {
                        "velocity": vel,
                        "vorticity": ds.vorticity.values[p],
                        "valid": ds.valid.values[p].astype(np.uint8),
                    },
                )
            )
    if volumes is not None:
        written.append(write_netcdf(out / "volumes.nc", volumes))
    return written
