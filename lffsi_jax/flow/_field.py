"""3D PIV of reconstructed volumes (using ``lffsi_jax.correlate.piv3d``) and the result as a
vector field in world units."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike, Bool, Float

from lffsi_jax.correlate import PIVSettings, piv3d
from lffsi_jax.flow._volume import VolumeGrid


class VectorField(eqx.Module):
    """x ``(nx,)``, y ``(ny,)``, z ``(nz,)``: vector positions, mm; velocity ``(nz, ny, nx, 3)``:
    (u, v, w) displacement per frame, mm/frame; snr, valid ``(nz, ny, nx)``."""

    x: Float[ArrayLike, " nx"]
    y: Float[ArrayLike, " ny"]
    z: Float[ArrayLike, " nz"]
    velocity: Float[ArrayLike, "nz ny nx 3"]
    snr: Float[ArrayLike, "nz ny nx"]
    valid: Bool[ArrayLike, "nz ny nx"]

    def points(self) -> Float[ArrayLike, "nz ny nx 3"]:
        """(x, y, z) of every vector, mm."""
        z, y, x = jnp.meshgrid(self.z, self.y, self.x, indexing="ij")
        return jnp.stack([x, y, z], axis=-1)

    @property
    def spacing(self) -> Float[ArrayLike, "3"]:
        """Grid spacing (dx, dy, dz), mm."""
        d = lambda a: a[1] - a[0] if a.shape[0] > 1 else jnp.ones((), a.dtype)  # noqa: E731
        return jnp.stack([d(self.x), d(self.y), d(self.z)])

    def to_xarray(self):
        """The field with the truth file's dims: ``velocity (x, y, z, component)`` mm/frame,
        ``snr`` and ``valid`` (x, y, z); so ``ds.velocity - truth.displacement.interp_like(ds)``
        compares them directly."""
        import numpy as np
        import xarray as xr

        xyz = (2, 1, 0)  # (z, y, x) → (x, y, z)
        coords = {
            c: (c, np.asarray(a), {"units": "mm"})
            for c, a in zip("xyz", (self.x, self.y, self.z), strict=True)
        }
        coords["component"] = ["x", "y", "z"]
        return xr.Dataset(
            {
                "velocity": (
                    ("x", "y", "z", "component"),
                    np.transpose(np.asarray(self.velocity), (*xyz, 3)),
                    {"units": "mm/frame", "long_name": "displacement per frame (u, v, w)"},
                ),
                "snr": (("x", "y", "z"), np.transpose(np.asarray(self.snr), xyz)),
                "valid": (
                    ("x", "y", "z"),
                    np.transpose(np.asarray(self.valid), xyz).astype(np.int8),
                ),
            },
            coords=coords,
        )


def field_from_piv(result, grid: VolumeGrid) -> VectorField:
    """Convert a ``correlate.PIVResult`` on volumes of ``grid`` (voxels, axes z, y, x) to mm."""
    pos, disp = result.positions, result.displacement
    x = grid.origin[0] + grid.voxel * pos[0, 0, :, 2]
    y = grid.origin[1] + grid.voxel * pos[0, :, 0, 1]
    z = grid.origin[2] + grid.voxel * pos[:, 0, 0, 0]
    vel = grid.voxel * disp[..., ::-1]
    return VectorField(x, y, z, vel, result.snr, result.valid)


def volume_piv(
    vol_a: Float[ArrayLike, "nz ny nx"],
    vol_b: Float[ArrayLike, "nz ny nx"],
    grid: VolumeGrid,
    windows: tuple | None = None,
    overlaps: tuple | None = None,
    *,
    settings: PIVSettings | None = None,
    **kw,
) -> VectorField:
    """Multipass window-deformation 3D PIV of two volumes on ``grid`` (paper Table 2 defaults,
    ``correlate.PIVSettings``); ``settings`` and ``kw`` go to ``correlate.piv3d`` (whose
    window-overlap correction is off by default: MART particles of a plenoptic camera are
    elongated along z, see there)."""
    if vol_a.shape != grid.shape or vol_b.shape != grid.shape:
        raise ValueError(
            f"volumes {vol_a.shape}, {vol_b.shape} must both have the grid shape {grid.shape}"
        )
    res = piv3d(vol_a, vol_b, windows, overlaps, settings=settings, **kw)
    return field_from_piv(res, grid)
