"""Image stacks on disk, read and written in bounded blocks.

``open_stack(path)`` gives a :class:`Stack` for a folder of TIFFs, a multi-page TIFF, a Zarr
array, a ``.npy`` file or an in-memory array, all with the same interface:

* ``shape`` ``(n_frames, H, W)``, ``dtype``, ``n_pixels = H*W``;
* ``read_frames(i0, i1)`` -> ``(i1-i0, H, W)``;
* ``read_pixels(p0, p1)`` -> ``(n_frames, p1-p0)``: the flat (row-major) pixel range of every frame.

Uncompressed TIFFs and ``.npy`` files are read with ``os.pread`` at computed byte offsets, not
memory-mapped, so the resident memory of the process is bounded by the block requested (a mapped
file counts towards RSS). Compressed TIFFs are decoded frame by frame (``read_pixels`` then decodes
every frame: correct but slow; prefer uncompressed stacks for out-of-core work).

Writers (:class:`StackWriter`) create a contiguous uncompressed multi-page TIFF (or ``.npy``)
under a temporary name in the destination folder, accept frame blocks or pixel blocks, and only
``commit()`` renames it into place: a failure leaves nothing half-written behind.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import tifffile

from lffsi_jax._types import NumArray

TIFF_SUFFIXES = (".tif", ".tiff")


class Stack:
    """A read-only ``(n_frames, H, W)`` stack; subclasses implement ``_frames`` and ``_pixels``."""

    def __init__(self, name: str, shape: tuple[int, int, int], dtype):
        self.name, self.shape, self.dtype = name, tuple(int(s) for s in shape), np.dtype(dtype)

    @property
    def n_frames(self) -> int:
        return self.shape[0]

    @property
    def frame_shape(self) -> tuple[int, int]:
        return self.shape[1], self.shape[2]

    @property
    def n_pixels(self) -> int:
        return self.shape[1] * self.shape[2]

    @property
    def nbytes(self) -> int:
        return self.n_frames * self.n_pixels * self.dtype.itemsize

    def read_frames(self, i0: int, i1: int) -> np.ndarray:
        """Frames ``i0:i1`` as ``(i1-i0, H, W)`` in the stack's dtype."""
        i0, i1 = _check_range(i0, i1, self.n_frames, "frame", self.name)
        return self._frames(i0, i1)

    def read_pixels(self, p0: int, p1: int) -> np.ndarray:
        """Flat pixels ``p0:p1`` of every frame as ``(n_frames, p1-p0)`` in the stack's dtype."""
        p0, p1 = _check_range(p0, p1, self.n_pixels, "pixel", self.name)
        return self._pixels(p0, p1)

    def close(self) -> None:  # optional hook
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, shape={self.shape}, dtype={self.dtype})"


def _check_range(a: int, b: int, n: int, what: str, name: str) -> tuple[int, int]:
    a, b = int(a), int(b)
    if not 0 <= a <= b <= n:
        raise ValueError(f"{name}: {what} range [{a}, {b}) outside [0, {n})")
    return a, b


class ArrayStack(Stack):
    """An in-memory (or memory-mapped) ``(n_frames, H, W)`` array."""

    def __init__(self, array: NumArray, name: str = "<array>"):
        array = np.asarray(array) if not isinstance(array, np.memmap) else array
        if array.ndim == 2:
            array = array[None]
        if array.ndim != 3:
            raise ValueError(f"{name}: expected a (n_frames, H, W) stack, got shape {array.shape}")
        super().__init__(name, array.shape, array.dtype)
        self._a = array

    def _frames(self, i0, i1):
        return np.asarray(self._a[i0:i1])

    def _pixels(self, p0, p1):
        return np.asarray(self._a.reshape(self.n_frames, -1)[:, p0:p1])


class RawFramesStack(Stack):
    """Frames stored uncompressed at known byte offsets (``.npy``, uncompressed TIFFs)."""

    def __init__(self, name, shape, dtype, locations: list[tuple[str, int]]):
        super().__init__(name, shape, dtype)
        self._loc = locations  # (file, byte offset of the frame's first pixel) per frame
        self._fds: dict[str, int] = {}

    def _fd(self, file: str) -> int:
        fd = self._fds.get(file)
        if fd is None:
            if len(self._fds) >= 256:  # bound open descriptors for folders of many files
                self.close()
            fd = self._fds[file] = os.open(file, os.O_RDONLY)
        return fd

    def _read(self, file: str, offset: int, out: NumArray) -> None:
        view = memoryview(out.reshape(-1).view(np.uint8))
        got = os.preadv(self._fd(file), [view], offset)
        if got != out.nbytes:
            raise ValueError(
                f"{file}: truncated (wanted {out.nbytes} bytes at offset {offset}, got {got})"
            )

    def _frames(self, i0, i1):
        out = np.empty((i1 - i0, *self.frame_shape), self.dtype)
        for j, (file, off) in enumerate(self._loc[i0:i1]):
            self._read(file, off, out[j])
        return out

    def _pixels(self, p0, p1):
        out = np.empty((self.n_frames, p1 - p0), self.dtype)
        step = self.dtype.itemsize
        for j, (file, off) in enumerate(self._loc):
            self._read(file, off + p0 * step, out[j])
        return out

    def close(self):
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()


class DecodedFramesStack(Stack):
    """Compressed TIFF frames: decoded one page at a time (``read_pixels`` decodes every frame)."""

    def __init__(self, name, shape, dtype, pages: list[tuple[str, int]]):
        super().__init__(name, shape, dtype)
        self._pages = pages  # (file, page index) per frame

    def _frames(self, i0, i1):
        out = np.empty((i1 - i0, *self.frame_shape), self.dtype)
        for j, (file, k) in enumerate(self._pages[i0:i1]):
            out[j] = tifffile.imread(file, key=k)
        return out

    def _pixels(self, p0, p1):
        out = np.empty((self.n_frames, p1 - p0), self.dtype)
        for j in range(self.n_frames):
            out[j] = self._frames(j, j + 1).reshape(-1)[p0:p1]
        return out


class ZarrStack(Stack):
    """A 3D Zarr array ``(n_frames, H, W)``; reads go through zarr's chunked slicing."""

    def __init__(self, array, name):
        super().__init__(name, array.shape, array.dtype)
        self._z = array

    def _frames(self, i0, i1):
        return np.asarray(self._z[i0:i1])

    def _pixels(self, p0, p1):
        w = self.shape[2]
        r0, r1 = p0 // w, -(-p1 // w)
        rows = np.asarray(self._z[:, r0:r1, :]).reshape(self.n_frames, -1)
        return rows[:, p0 - r0 * w : p1 - r0 * w]


def _tiff_frames(file: Path) -> tuple[tuple[int, ...], np.dtype, list, bool]:
    """Frame shape, dtype, per-frame (file, offset or page), and whether they are raw offsets."""
    try:
        with tifffile.TiffFile(file) as tf:
            series = tf.series[0]
            shape = series.shape
            dtype = np.dtype(series.dtype).newbyteorder(tf.byteorder)
            if len(shape) == 2:
                shape = (1, *shape)
            if len(shape) != 3:
                raise ValueError(
                    f"{file}: expected grey-scale frames, got a TIFF series of shape {shape}"
                )
            frame_bytes = shape[1] * shape[2] * dtype.itemsize
            if series.dataoffset is not None:
                locs = [(str(file), series.dataoffset + i * frame_bytes) for i in range(shape[0])]
                return shape, dtype, locs, True
            return shape, dtype, [(str(file), i) for i in range(shape[0])], False
    except (tifffile.TiffFileError, OSError) as err:
        raise ValueError(f"{file}: cannot read as TIFF ({err})") from None


def open_stack(path: str | Path | NumArray) -> Stack:
    """Open a stack: folder of 2D TIFFs (sorted by name), multi-page TIFF, ``.npy``, Zarr array
    (a ``.zarr`` folder holding one array), or an in-memory array. Errors name the path."""
    if isinstance(path, np.ndarray):
        return ArrayStack(path)
    path = Path(path)
    name = str(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if path.suffix == ".npy":
        try:
            arr = np.load(path, mmap_mode="r")
        except ValueError as err:
            raise ValueError(f"{path}: cannot read as .npy ({err})") from None
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3 or not arr.flags.c_contiguous:
            raise ValueError(
                f"{path}: expected a C-ordered (n_frames, H, W) array, got shape {arr.shape}"
            )
        off, shape, dtype = arr.offset, arr.shape, arr.dtype
        del arr
        fb = shape[1] * shape[2] * dtype.itemsize
        return RawFramesStack(name, shape, dtype, [(name, off + i * fb) for i in range(shape[0])])
    if path.suffix in TIFF_SUFFIXES:
        shape, dtype, locs, raw = _tiff_frames(path)
        cls = RawFramesStack if raw else DecodedFramesStack
        return cls(name, shape, dtype, locs)
    if path.is_dir() and (
        path.suffix == ".zarr" or (path / "zarr.json").exists() or (path / ".zarray").exists()
    ):
        import zarr

        try:
            z = zarr.open(str(path), mode="r")
        except Exception as err:  # zarr raises several types for damaged stores
            raise ValueError(f"{path}: cannot open as Zarr ({err})") from None
        if not hasattr(z, "shape"):
            arrays = list(z.array_keys())
            if len(arrays) != 1:
                raise ValueError(f"{path}: Zarr group holds {arrays}; pass the array's own folder")
            z = z[arrays[0]]
        if z.ndim != 3:
            raise ValueError(f"{path}: expected a (n_frames, H, W) Zarr array, got shape {z.shape}")
        return ZarrStack(z, name)
    if path.is_dir():
        files = sorted(
            p
            for p in path.iterdir()
            if p.suffix.lower() in TIFF_SUFFIXES and not p.name.startswith(".")
        )
        if not files:
            raise ValueError(f"{path}: folder holds no .tif/.tiff files")
        first_shape, dtype, _, _ = _tiff_frames(files[0])
        locs, all_raw = [], True
        for f in files:
            shape, dt, loc, raw = _tiff_frames(f)
            if shape[0] != 1 or shape[1:] != first_shape[1:] or dt != dtype:
                raise ValueError(
                    f"{f}: frame of shape {shape[1:]} {dt} (x{shape[0]}) differs from "
                    f"{files[0].name}'s {first_shape[1:]} {dtype}; all frames in {path} must be "
                    "single 2D images of one shape"
                )
            locs += loc
            all_raw &= raw
        n = len(files)
        if not all_raw:
            return DecodedFramesStack(
                name, (n, *first_shape[1:]), dtype, [(str(f), 0) for f in files]
            )
        return RawFramesStack(name, (n, *first_shape[1:]), dtype, locs)
    raise ValueError(f"{path}: not a stack (expected a folder of TIFFs, .tif/.tiff, .npy or .zarr)")


class StackWriter:
    """Atomic writer of a ``(n_frames, H, W)`` uncompressed stack (multi-page TIFF or ``.npy``).

    Data go to a temporary file next to ``path``; ``commit()`` renames it into place, ``abort()``
    (or leaving a ``with`` block by an exception) deletes it. Blocks are written with ``os.pwrite``.
    """

    def __init__(self, path: str | Path, shape: tuple[int, int, int], dtype):
        self.path, self.shape, self.dtype = (
            Path(path),
            tuple(int(s) for s in shape),
            np.dtype(dtype),
        )
        if len(self.shape) != 3 or min(self.shape) < 1:
            raise ValueError(f"{path}: writer needs a (n_frames, H, W) shape, got {shape}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp"
        )
        os.close(fd)
        self._tmp = Path(tmp)
        try:
            if self.path.suffix == ".npy":
                mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=self.dtype, shape=self.shape)
                offset = mm.offset
            elif self.path.suffix in TIFF_SUFFIXES:
                mm = tifffile.memmap(
                    tmp, shape=self.shape, dtype=self.dtype, photometric="minisblack"
                )
                offset = mm.offset
            else:
                raise ValueError(f"{path}: output must end in .tif, .tiff or .npy")
            del mm
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise
        self._offset = int(offset)
        self._fd = os.open(tmp, os.O_WRONLY)
        self.n_pixels = self.shape[1] * self.shape[2]

    def _pwrite(self, data: NumArray, offset: int) -> None:
        buf = memoryview(np.ascontiguousarray(data, self.dtype).reshape(-1).view(np.uint8))
        while len(buf):
            n = os.pwrite(self._fd, buf, offset)
            buf, offset = buf[n:], offset + n

    def write_frames(self, i0: int, frames: NumArray) -> None:
        """Write ``frames`` ``(n, H, W)`` at frame index ``i0``."""
        frames = np.asarray(frames)
        if frames.shape[1:] != self.shape[1:] or not 0 <= i0 <= i0 + len(frames) <= self.shape[0]:
            raise ValueError(
                f"{self.path}: frames {frames.shape} at {i0} do not fit stack {self.shape}"
            )
        self._pwrite(frames, self._offset + i0 * self.n_pixels * self.dtype.itemsize)

    def write_pixels(self, p0: int, block: NumArray) -> None:
        """Write ``block`` ``(n_frames, b)`` at flat pixel ``p0`` of every frame."""
        block = np.ascontiguousarray(block, self.dtype)
        if (
            block.ndim != 2
            or block.shape[0] != self.shape[0]
            or not 0 <= p0 <= p0 + block.shape[1] <= self.n_pixels
        ):
            raise ValueError(
                f"{self.path}: pixel block {block.shape} at {p0} does not fit stack {self.shape}"
            )
        step, fb = self.dtype.itemsize, self.n_pixels * self.dtype.itemsize
        for j in range(self.shape[0]):
            self._pwrite(block[j], self._offset + j * fb + p0 * step)

    def commit(self) -> Path:
        if self._fd is not None:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = None
            os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        self._tmp.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def write_stack(path: str | Path, data: NumArray) -> Path:
    """Write a whole ``(n_frames, H, W)`` array atomically as a multi-page TIFF or ``.npy``."""
    data = np.asarray(data)
    if data.ndim == 2:
        data = data[None]
    with StackWriter(path, data.shape, data.dtype) as w:
        w.write_frames(0, data)
    return Path(path)
