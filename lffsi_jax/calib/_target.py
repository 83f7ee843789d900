"""Dot-grid calibration target: the target file (dot detection and grid indexing: ``_dots``).

Target file (TOML; image paths relative to the file)::

    [target]
    kind = "dot_grid"
    pitch_mm = 1.0
    dot_diameter_mm = 0.45
    dots = "bright"            # optional: "bright" (default) or "dark" dots on the background
    [[positions]]
    file = "calib/z-20.000.tif"
    z_mm = -20.0

World frame: the grid node nearest the optical axis is the origin (x = y = 0); x and y follow the
grid rows/columns, oriented like the camera's x and y (the image of +x points along
sign(M)·s, M the magnification).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, NamedTuple

from pydantic import BaseModel, ConfigDict, Field

from lffsi_jax.io._validation import load_toml, validate


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TargetSection(_Strict):
    kind: Literal["dot_grid"]
    pitch_mm: float = Field(gt=0)
    dot_diameter_mm: float = Field(gt=0)
    dots: Literal["bright", "dark"] = "bright"


class PositionSection(_Strict):
    file: str
    z_mm: float


class TargetFile(_Strict):
    target: TargetSection
    positions: list[PositionSection] = Field(min_length=1)


class Target(NamedTuple):
    """A loaded target file: grid geometry, and the images (absolute paths) with depths (mm)."""

    pitch_mm: float
    dot_diameter_mm: float
    dark_dots: bool
    files: tuple[Path, ...]
    z_mm: tuple[float, ...]
    source: Path


def load_target(path: str | Path) -> Target:
    """Read and validate a target file; errors name the file and the key."""
    path = Path(path)
    tf = validate(TargetFile, load_toml(path), str(path))
    files = tuple(
        (path.parent / p.file) if not Path(p.file).is_absolute() else Path(p.file)
        for p in tf.positions
    )
    for i, f in enumerate(files):
        if not f.is_file():
            raise FileNotFoundError(f"{path}: positions[{i}].file: no such image {f}")
    return Target(
        tf.target.pitch_mm,
        tf.target.dot_diameter_mm,
        tf.target.dots == "dark",
        files,
        tuple(p.z_mm for p in tf.positions),
        path,
    )
