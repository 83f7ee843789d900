"""Particle tracks on disk (``lffsi track``, ``lffsi run``), written atomically.

* ``tracks.nc`` (xarray, h5netcdf): ``position``, ``velocity``, ``acceleration``
  ``(track, frame, xyz)`` in mm, mm/frame, mm/frame² (NaN where a track is absent), and
  ``position_sigma`` (the fit's 1σ, mm) where known; the Eulerian
  bins ``u``, ``v``, ``w`` ``(pair, z, y, x)`` in mm/frame with ``count`` (and ``u_sigma``,
  ``v_sigma``, ``w_sigma``: the 1σ of each value, where known; ``support``: the points of a
  linear bin's fit, 0 where it fell back to its support's weighted mean, where binned so), on
  coordinates ``x``, ``y``, ``z`` (mm) and ``pair``/``frame_a`` like ``flow.nc``;
  ``n_detected (frame)``; the track statistics as attributes, and ``bin_guide``: the components
  whose bins the PIV field guided (``"none"``, ``"uv"``, ``"uvw"``; also ``guided_by_piv`` 0/1
  on ``u``, ``v``, ``w``, which ``results.nc``'s ``track_u`` … keep).
* ``results.nc`` of ``lffsi run`` holds them too, beside the PIV field (:func:`add_tracks`).
* ``tracks.vtp``: one VTK polyline per track through its points, with point data
  ``velocity``, ``acceleration``, ``track`` and ``frame`` (opens in ParaView).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lffsi_jax.io._atomic import atomic_write
from lffsi_jax.track import TrackBins, Tracks

_SIGMA_POS = {"units": "mm", "long_name": "1σ of the position (the particle fit's)"}
_SIGMA_BIN = {"units": "mm/frame", "long_name": "1σ of the bin's value, from the positions' 1σ"}
_SUPPORT = {"long_name": "track points in the bin's linear fit (0: the support's weighted mean)"}


def tracks_dataset(tracks: Tracks, bins: TrackBins, *, attrs: dict | None = None):
    """The Dataset of ``tracks.nc``."""
    import xarray as xr

    _, vel, acc = tracks.derivatives()
    tdims = ("track", "frame", "xyz")
    bdims = ("pair", "z", "y", "x")
    data = {
        "position": (tdims, tracks.position.astype(np.float32), {"units": "mm"}),
        "velocity": (tdims, vel.astype(np.float32), {"units": "mm/frame"}),
        "acceleration": (tdims, acc.astype(np.float32), {"units": "mm/frame^2"}),
        "n_detected": ("frame", tracks.n_detected.astype(np.int32)),
        "count": (bdims, bins.count, {"long_name": "track points per bin"}),
    }
    for i, c in enumerate("uvw"):
        # guided: the PIV field carried the points to the bin centres (results.nc keeps it)
        meta = {"units": "mm/frame", "guided_by_piv": int(c in bins.guided)}
        data[c] = (bdims, bins.velocity[..., i].astype(np.float32), meta)
        if bins.sigma is not None:
            data[f"{c}_sigma"] = (bdims, bins.sigma[..., i].astype(np.float32), _SIGMA_BIN)
    if bins.support is not None:
        data["support"] = (bdims, bins.support.astype(np.int32), _SUPPORT)
    if tracks.sigma is not None:
        data["position_sigma"] = (tdims, tracks.sigma.astype(np.float32), _SIGMA_POS)
    n_pairs = bins.count.shape[0]
    coords = {
        "x": ("x", bins.x, {"units": "mm"}),
        "y": ("y", bins.y, {"units": "mm"}),
        "z": ("z", bins.z, {"units": "mm"}),
        "pair": np.arange(n_pairs),
        "frame_a": ("pair", np.arange(n_pairs)),
        "frame": np.arange(tracks.n_frames),
        "track": np.arange(tracks.n_tracks),
        "xyz": ["x", "y", "z"],
    }
    a = {"half_window": tracks.half_window, "order": tracks.order, "bin_guide": bins.guided}
    a.update(attrs or {})
    a = {k: (json.dumps(v) if isinstance(v, (list, dict)) else v) for k, v in a.items()}
    return xr.Dataset(data, coords=coords, attrs=a)


def add_tracks(ds, tracks: Tracks, bins: TrackBins):
    """``ds`` (a ``results.nc`` Dataset: the PIV field on ``pair, z, y, x``) with the tracks and
    their bins beside the field: ``track_position``, ``track_velocity (track, frame, xyz)`` mm,
    mm/frame; ``track_u``, ``track_v``, ``track_w``, ``track_count (pair, z, y, x)``.

    Raises ValueError when the bins' grid or pairs differ from the field's."""
    for c, a in zip("xyz", (bins.x, bins.y, bins.z), strict=True):
        if c not in ds.coords or ds[c].size != a.size or not np.allclose(ds[c].values, a):
            raise ValueError(
                f"the track bins' {c} axis ({a.size} centres) is not the PIV field's: bin the "
                "tracks on the run's flow grid (track.bin_tracks(tracks, field))"
            )
    if ds.sizes.get("pair") != bins.count.shape[0]:
        raise ValueError(
            f"the track bins hold {bins.count.shape[0]} frame pairs, the PIV field "
            f"{ds.sizes.get('pair')}: track the same frames as the flow"
        )
    tr = tracks_dataset(tracks, bins)
    out = ds.assign_coords(track=tr.track.values, xyz=tr.xyz.values)
    for name in ("position", "velocity", "u", "v", "w", "count"):
        out[f"track_{name}"] = (tr[name].dims, tr[name].values, tr[name].attrs)
    return out


def read_tracks(path: str | Path) -> tuple[Tracks, TrackBins]:
    """The tracks and bins of a ``tracks.nc``; ValueError naming the file if it is not one."""
    import xarray as xr

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with xr.open_dataset(path, engine="h5netcdf") as ds:
            ds.load()
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a NetCDF file ({err})") from None
    missing = {"position", "n_detected", "u", "v", "w", "count"} - set(ds.data_vars)
    if missing:
        raise ValueError(f"{path}: not a tracks.nc file (no {sorted(missing)})")
    sig = ds.position_sigma.values.astype(float) if "position_sigma" in ds else None
    tracks = Tracks(
        ds.position.values.astype(float),
        ds.n_detected.values.astype(int),
        int(ds.attrs.get("half_window", 2)),
        int(ds.attrs.get("order", 2)),
        sig,
    )
    vel = np.stack([ds[c].values for c in "uvw"], -1)
    bsig = None
    if all(f"{c}_sigma" in ds for c in "uvw"):
        bsig = np.stack([ds[f"{c}_sigma"].values for c in "uvw"], -1).astype(float)
    sup = ds["support"].values if "support" in ds else None
    guided = str(ds.attrs.get("bin_guide", "none"))
    bins = TrackBins(
        ds.x.values, ds.y.values, ds.z.values, vel, ds["count"].values, bsig, sup, guided
    )
    return tracks, bins


def write_tracks_vtp(path: str | Path, tracks: Tracks) -> Path:
    """Every track as a VTK polyline through its present points (gaps joined)."""
    import pyvista as pv

    _, vel, acc = tracks.derivatives()
    present = tracks.present
    tid, frame = np.nonzero(present)  # track-major: each track's points in frame order
    n_pts = present.sum(1)
    start = np.cumsum(n_pts) - n_pts  # each track's first point id
    nk, sk = n_pts[n_pts >= 2], start[n_pts >= 2]
    # connectivity: [n, id_0, …, id_n-1] per track of two or more points
    off = np.cumsum(nk + 1) - (nk + 1)
    lines = np.empty(int((nk + 1).sum()), np.int64)
    lines[off] = nk
    rank = np.arange(nk.sum()) - np.repeat(np.cumsum(nk) - nk, nk)
    lines[np.repeat(off, nk) + 1 + rank] = np.repeat(sk, nk) + rank
    if not present.any():  # no track: an empty PolyData (VTK refuses empty point arrays)
        return atomic_write(path, lambda tmp: pv.PolyData().save(tmp), suffix=".vtp")
    poly = pv.PolyData(tracks.position[present].astype(np.float32))
    if lines.size:
        poly.lines = lines
    poly.point_data["velocity"] = np.nan_to_num(vel[present]).astype(np.float32)
    poly.point_data["acceleration"] = np.nan_to_num(acc[present]).astype(np.float32)
    poly.point_data["track"] = tid.astype(np.int32)
    poly.point_data["frame"] = frame.astype(np.int32)
    return atomic_write(path, lambda tmp: poly.save(tmp), suffix=".vtp")


def write_tracks(
    out: str | Path, tracks: Tracks, bins: TrackBins, *, vtk: bool = True, attrs=None
) -> list[Path]:
    """``out/tracks.nc`` and (with ``vtk``) ``out/tracks.vtp``; returns the paths written."""
    from lffsi_jax.io.fields import write_netcdf

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [write_netcdf(out / "tracks.nc", tracks_dataset(tracks, bins, attrs=attrs))]
    if vtk:
        written.append(write_tracks_vtp(out / "tracks.vtp", tracks))
    return written
