"""Single-image TIFF I/O with atomic writes and checked reads."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tifffile

from lffsi_jax._types import NumArray
from lffsi_jax.io._atomic import atomic_write


def write_tiff(path: str | Path, image: NumArray) -> None:
    """Write ``image`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    atomic_write(path, lambda tmp: tifffile.imwrite(tmp, np.asarray(image)))


def read_tiff(path: str | Path, *, bit_depth: int | None = None) -> np.ndarray:
    """Read one 2D image; errors name the file (missing, truncated, not 2D, over ``bit_depth``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        img = tifffile.imread(path)
    except Exception as err:  # tifffile raises several types for damaged files
        raise ValueError(f"{path}: cannot read as TIFF ({err})") from None
    if img.ndim != 2:
        raise ValueError(f"{path}: expected one 2D image, got shape {img.shape}")
    if (
        bit_depth is not None
        and np.issubdtype(img.dtype, np.integer)
        and int(img.max()) >= 2**bit_depth
    ):
        raise ValueError(
            f"{path}: values up to {int(img.max())} exceed the camera's {bit_depth}-bit range"
        )
    return img
