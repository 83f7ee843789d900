"""A sequence of vector fields (one per frame pair) and its xarray form (``flow.nc``)."""

from __future__ import annotations

import equinox as eqx
import numpy as np

from lffsi_jax._types import FloatLike
from lffsi_jax.flow._volume import VolumeGrid
from lffsi_jax.flow._vorticity import to_physical, vorticity


class FlowSeries(eqx.Module):
    """The flow of a sequence: ``fields``, one :class:`VectorField` per consecutive frame pair;
    the volume ``grid``; the ``settings`` that made it; the MART ``volumes`` (nz, ny, nx) per
    frame when kept, else None; the views' samples per lenslet along s (``view_resample``) and
    the factored geometry's largest deviation from the lines of sight (px)."""

    fields: list
    grid: VolumeGrid
    settings: object
    volumes: list | None = None
    view_resample: int = 1
    geometry_residual_px: float = 0.0

    def to_xarray(self, frame_rate_hz: FloatLike | None = None):
        """``flow.nc``'s Dataset: ``u``, ``v``, ``w`` (pair, z, y, x) in mm/frame (and
        ``*_physical`` in mm/s with ``frame_rate_hz``), ``vorticity`` (…, component) 1/frame,
        ``valid``, ``snr``; coordinates x, y, z (mm), pair and frame_a."""
        import xarray as xr

        f0 = self.fields[0]
        vel = np.stack([np.asarray(f.velocity) for f in self.fields])  # (pair, z, y, x, 3)
        vort = np.stack([np.asarray(vorticity(f.velocity, f.spacing)) for f in self.fields])
        dims = ("pair", "z", "y", "x")
        data = {c: (dims, vel[..., i], {"units": "mm/frame"}) for i, c in enumerate("uvw")}
        data["vorticity"] = (
            (*dims, "component"),
            vort,
            {"units": "1/frame", "components": "x y z"},
        )
        data["valid"] = (dims, np.stack([np.asarray(f.valid) for f in self.fields]).astype(np.int8))
        data["snr"] = (dims, np.stack([np.asarray(f.snr) for f in self.fields]))
        if frame_rate_hz is not None:
            for i, c in enumerate("uvw"):
                data[f"{c}_physical"] = (
                    dims,
                    np.asarray(to_physical(vel[..., i], frame_rate_hz)),
                    {"units": "mm/s"},
                )
            data["vorticity_physical"] = (
                (*dims, "component"),
                np.asarray(to_physical(vort, frame_rate_hz)),
                {"units": "1/s"},
            )
        n = len(self.fields)
        coords = {
            "x": ("x", np.asarray(f0.x), {"units": "mm"}),
            "y": ("y", np.asarray(f0.y), {"units": "mm"}),
            "z": ("z", np.asarray(f0.z), {"units": "mm"}),
            "pair": np.arange(n),
            "frame_a": ("pair", np.arange(n)),
            "component": ["x", "y", "z"],
        }
        s = self.settings
        attrs = {
            k: (list(v) if isinstance(v, tuple) else v)
            for k, v in (
                ("background", s.background),
                ("threshold", s.threshold),
                ("view_blur_lenslets", s.view_blur),
                ("voxel_mm", s.voxel_mm),
                ("volume_mm", s.volume_mm),
                ("iterations", s.iterations),
                ("relaxation", s.relaxation),
                ("views_per_block", s.views_per_block),
                ("windows", s.windows),
                ("overlaps", s.overlaps),
            )
        }
        attrs.update(
            view_resample=self.view_resample, geometry_residual_px=self.geometry_residual_px
        )
        if frame_rate_hz is not None:
            attrs["frame_rate_hz"] = frame_rate_hz
        return xr.Dataset(data, coords=coords, attrs=attrs)

    def volumes_xarray(self):
        """The kept MART volumes as a Dataset: ``intensity`` (frame, z, y, x), coordinates mm."""
        import xarray as xr

        if self.volumes is None:
            raise ValueError("no volumes were kept (reconstruct_pairs(..., keep_volumes=True))")
        g = self.grid
        return xr.Dataset(
            {"intensity": (("frame", "z", "y", "x"), np.stack(self.volumes))},
            coords={c: (c, np.asarray(g.axis(k)), {"units": "mm"}) for k, c in enumerate("xyz")},
        )
