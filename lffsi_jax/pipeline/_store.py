"""The run's per-item results in one Zarr store (``RUN/results.zarr``), written by region.

One group per stage (``surface`` per frame, ``volume`` per frame, ``pair`` per frame pair).
Every array has the item axis first with one chunk per item, so concurrent tasks (Dask
workers) write disjoint chunks; a ``done`` flag per item is written last, so an item whose task
was killed mid-write counts as not done and is redone. A group's ``hash`` attribute is the hash
of everything its items depend on: a changed config or input resets the group. The store is
Zarr format 2 with consolidated metadata and xarray's dimension names, so
``xarray.open_zarr(store, group="pair")`` opens a group directly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from lffsi_jax._types import NumArray

# per stage: array name → (item dims, dtype); the item axis ("frame" or "pair") comes first
LAYOUT = {
    "surface": (
        "frame",
        {
            "xyz": (("point", "component"), "f4"),
            "residual": (("point",), "f4"),
            "confidence": (("point",), "f4"),
            "sigma": (("point", "component"), "f4"),
            "valid": (("point",), "i1"),
            "st": (("point", "st"), "f4"),
            "slope": (("point",), "f4"),
            "inlier_fraction": (("point",), "f4"),
        },
    ),
    "volume": ("frame", {"intensity": (("vz", "vy", "vx"), "f4")}),
    "pair": (
        "pair",
        {
            "velocity": (("z", "y", "x", "component"), "f4"),
            "snr": (("z", "y", "x"), "f4"),
            "valid": (("z", "y", "x"), "i1"),
        },
    ),
}


class ItemStore:
    """Per-item results of a run at ``path`` (a Zarr v3 store, created on first use)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def _root(self, mode: str = "a"):
        return zarr.open_group(str(self.path), mode=mode, zarr_format=2)

    def prepare(
        self,
        stage: str,
        key: str,
        n_items: int,
        sizes: dict[str, int],
        coords: dict | None = None,
        counts: tuple = (),
        reset: bool = False,
    ) -> None:
        """Create (or, when ``key`` changed or ``reset``, recreate empty) the ``stage`` group for
        ``n_items`` items of the given dimension ``sizes``; ``coords``: 1D coordinate arrays."""
        item_dim, arrays = LAYOUT[stage]
        root = self._root()
        if (
            not reset
            and stage in root
            and root[stage].attrs.get("hash") == key
            and root[stage]["done"].shape == (n_items,)
        ):
            return
        g = root.create_group(stage, overwrite=True)
        for name, (dims, dtype) in arrays.items():
            shape = tuple(sizes[d] for d in dims)
            a = g.create_array(
                name, shape=(n_items, *shape), chunks=(1, *shape), dtype=dtype, fill_value=None
            )
            a.attrs["_ARRAY_DIMENSIONS"] = [item_dim, *dims]
        g.create_array("done", shape=(n_items,), chunks=(1,), dtype="i1", fill_value=None).attrs[
            "_ARRAY_DIMENSIONS"
        ] = [item_dim]
        for name, values in (coords or {}).items():
            v = np.asarray(values)
            a = g.create_array(name, shape=v.shape, dtype=v.dtype, fill_value=None)
            a[...] = v
            a.attrs["_ARRAY_DIMENSIONS"] = [name]
        g.attrs.update({"hash": key, "counts": list(counts)})
        zarr.consolidate_metadata(str(self.path))

    def done(self, stage: str) -> np.ndarray:
        """(n_items,) bool: the items whose results are complete."""
        return np.asarray(self._root("r")[stage]["done"][...], bool)

    def write(self, stage: str, k: int, arrays: dict[str, NumArray]) -> None:
        """Item ``k``'s arrays (shapes without the item axis), then its done flag."""
        g = self._root()[stage]
        for name, a in arrays.items():
            arr = g[name]
            a = np.asarray(a)
            if a.shape != arr.shape[1:]:
                raise ValueError(
                    f"{self.path}/{stage}/{name}: item {k} has shape "
                    f"{a.shape}, expected {arr.shape[1:]}"
                )
            arr[k] = a.astype(arr.dtype)
        g["done"][k] = 1

    def read(self, stage: str, k: int) -> dict[str, np.ndarray]:
        g = self._root("r")[stage]
        return {name: np.asarray(g[name][k]) for name in LAYOUT[stage][1]}

    def attrs(self, stage: str) -> dict:
        return dict(self._root("r")[stage].attrs)

    def coords(self, stage: str, names) -> dict[str, np.ndarray]:
        g = self._root("r")[stage]
        return {n: np.asarray(g[n][...]) for n in names}
