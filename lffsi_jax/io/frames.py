"""Particle-frame inputs of ``lffsi flow`` / ``lffsi track``: raw frames or perspective views.

``open_particle_frames(path)`` accepts

* raw frames: a (multi-page) TIFF or a folder of TIFFs (e.g. ``lffsi separate``'s
  ``particles.tif``), returned as a :class:`~lffsi_jax.io.stacks.Stack` to decode with the
  calibration's lenslet grid;
* perspective views: a NetCDF file with variable ``views (frame, view, t, s)`` and coordinates
  ``u``, ``v`` ``(view,)`` (px from the microimage centre); a ``.npy`` file
  ``(n_frames, n_views, n_t, n_s)``; or a folder of ``.npy`` files, one ``(n_views, n_t, n_s)``
  per frame (sorted by name; the perspectives are then a square grid, see
  :func:`square_uv`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.io.stacks import Stack, open_stack


class ViewFrames(NamedTuple):
    """Perspective views on disk: ``read(i)`` → (K, n_t, n_s) float32, ``n`` frames, the
    ``shape`` (K, n_t, n_s) and the perspectives ``uv`` (K, 2) px (None: not in the file)."""

    read: Callable[[int], NumArray]
    n: int
    shape: tuple[int, int, int]
    uv: NumArray | None
    name: str


def is_raw(path: Path) -> bool:
    """True for raw TIFF frames (a TIFF file or a folder holding TIFFs)."""
    path = Path(path)
    return path.suffix.lower() in (".tif", ".tiff") or (path.is_dir() and any(path.glob("*.tif*")))


def square_uv(n_views: int, radius: float, name: str) -> np.ndarray:
    """(K, 2) perspectives of a square √K × √K view grid with u, v from −radius to +radius px."""
    m = round(np.sqrt(n_views))
    if m * m != n_views:
        raise ValueError(
            f"{name}: {n_views} views are not a square grid; give a NetCDF "
            "file with u, v coordinates"
        )
    u = np.linspace(-radius, radius, m, dtype=np.float32)
    return np.stack(np.meshgrid(u, u, indexing="xy"), -1).reshape(-1, 2)


def open_particle_frames(path: str | Path) -> Stack | ViewFrames:
    """Raw frames (a :class:`Stack`) or perspective views (:class:`ViewFrames`) at ``path``;
    errors name the file and say what is expected."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if is_raw(path):
        return open_stack(path)
    if path.is_dir():
        files = sorted(path.glob("*.npy"))
        if not files:
            raise ValueError(f"{path}: folder holds neither .tif frames nor .npy view files")
        shape = np.load(files[0], mmap_mode="r").shape
        for f in files[1:]:
            if np.load(f, mmap_mode="r").shape != shape:
                raise ValueError(
                    f"{f}: frame shape differs from {files[0].name}'s {shape}; all frames must "
                    "have the same (n_views, n_t, n_s)"
                )
        out = ViewFrames(
            lambda i: np.load(files[i]).astype(np.float32), len(files), shape, None, str(path)
        )
    elif path.suffix == ".npy":
        arr = np.load(path, mmap_mode="r")
        if arr.ndim != 4:
            raise ValueError(
                f"{path}: expected (n_frames, n_views, n_t, n_s), got shape {arr.shape}"
            )
        out = ViewFrames(
            lambda i: np.asarray(arr[i], np.float32), arr.shape[0], arr.shape[1:], None, str(path)
        )
    elif path.suffix in (".nc", ".h5", ".netcdf"):
        import xarray as xr

        try:
            ds = xr.open_dataset(path)
        except (OSError, ValueError) as err:
            raise ValueError(f"{path}: not a readable NetCDF file ({err})") from None
        if "views" not in ds or ds["views"].ndim != 4:
            raise ValueError(f"{path}: needs a variable 'views' with dims (frame, view, t, s)")
        if "u" not in ds or "v" not in ds:
            raise ValueError(f"{path}: needs coordinates 'u' and 'v' along 'view' (px)")
        da = ds["views"]
        uv = np.stack([ds["u"].values, ds["v"].values], axis=1).astype(np.float32)
        out = ViewFrames(
            lambda i: np.asarray(da[i].values, np.float32), da.shape[0], da.shape[1:], uv, str(path)
        )
    else:
        raise ValueError(
            f"{path}: particle frames must be raw TIFF frames, a .nc or .npy file "
            "or a folder of .npy files"
        )
    if len(out.shape) != 3:
        raise ValueError(f"{path}: each frame must be (n_views, n_t, n_s), got {out.shape}")
    if out.uv is not None and out.uv.shape[0] != out.shape[0]:
        raise ValueError(f"{path}: {out.uv.shape[0]} (u, v) pairs for {out.shape[0]} views")
    return out._replace(shape=tuple(int(v) for v in out.shape))
