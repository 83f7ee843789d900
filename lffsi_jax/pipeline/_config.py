"""Validated configuration of ``lffsi run``: inputs, every algorithm parameter (the paper's
tables as defaults), outputs. Unknown keys are errors naming the file and the key."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from lffsi_jax.io._validation import load_toml, validate

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
DEFAULT_RUN = CONFIGS / "default_run.toml"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class InputCfg(_Strict):
    """Either ``synthetic`` (a ``lffsi synth`` TOML, relative to this config) or real data paths."""

    synthetic: str | None = None
    n_frames: int | None = Field(default=None, ge=2)  # override the synthetic case's frame count
    frames: str | None = None  # folder of raw 16-bit TIFF frames
    white: str | None = None
    dark: str | None = None
    target: str | None = None  # target.toml
    camera: str | None = None  # camera.toml
    frame_rate_hz: float | None = Field(default=None, gt=0)  # real data (synthetic: from its config)

    @model_validator(mode="after")
    def _one_source(self):
        real = [k for k in ("frames", "white", "target", "camera") if getattr(self, k) is not None]
        if self.synthetic is not None and real:
            raise ValueError(f"give either 'synthetic' or real data paths, not both (got {real})")
        if self.synthetic is None and real and len(real) < 4:
            missing = sorted({"frames", "white", "target", "camera"} - set(real))
            raise ValueError(f"real data needs frames, white, target and camera; missing {missing}")
        return self


class CalibrationCfg(_Strict):
    order: Literal[3, 4] = 3  # DLFC polynomial order
    z_order: int | None = Field(default=None, ge=0)  # extra depth terms (None: `lffsi calibrate`'s default)
    uv_radius: float | None = Field(default=None, ge=1)  # perspectives used for the fit, px


class SeparationCfg(_Strict):
    modes: int | Literal["auto"] = "auto"
    rule: Literal["mendez", "knee", "energy"] = "knee"
    method: Literal["auto", "snapshots", "rsvd"] = "auto"
    power_iters: int = Field(default=2, ge=0)


class ViewsCfg(_Strict):
    uv_radius: float = Field(default=4.0, ge=1)  # integer perspectives with u²+v² ≤ r², px (4: 49 views)


class SurfaceCfg(_Strict):
    windows: list[int] = [64, 32, 32]  # Table 2: disparity windows per pass, px
    overlaps: list[int] = [32, 16, 16]
    snr: float = Field(default=4.0, ge=0)  # minimum correlation peak ratio
    ransac_threshold: float = Field(default=0.2, gt=0)  # microlens units
    grid_mm: float = Field(default=0.5, gt=0)  # spacing of the gridded height map
    snr_exclusion: int = Field(default=4, ge=1)  # peak-ratio exclusion half-width, px (≈ speckle radius)
    min_inliers: int = Field(default=8, ge=2)  # fewest RANSAC inlier views of a point
    min_inlier_fraction: float = Field(default=0.5, ge=0, le=1)
    min_texture: float = Field(default=0.1, ge=0)  # smallest window texture (~1 typical; 0 disables)
    outlier_threshold: float = Field(default=2.0, ge=0)  # point-vs-neighbour-plane outlier test (0 disables)
    icgn: bool = False  # refine every disparity by IC-GN (removes the multipass bias; ≈ 3× slower)
    z_range_mm: tuple[float, float] | None = None  # where the structure can be; points outside are dropped
    view_kernel: Literal["gaussian", "bilinear"] = "gaussian"  # view sampling (lightfield.perspective_views)

    @model_validator(mode="after")
    def _passes(self):
        if len(self.windows) != len(self.overlaps):
            raise ValueError("windows and overlaps need one value per pass each")
        return self

    @field_validator("z_range_mm")
    @classmethod
    def _ordered(cls, v):
        if v is not None and not v[0] < v[1]:
            raise ValueError(f"{list(v)} must be [lower, upper] with lower < upper")
        return v


class FlowCfg(_Strict):
    volume_mm: tuple[float, float, float, float, float, float] | None = None  # x0 x1 y0 y1 z0 z1
    voxel_mm: float = Field(default=0.1, gt=0)  # Table 2: 0.1 mm
    iterations: int = Field(default=8, ge=1)  # Table 2: 8
    relaxation: float = Field(default=0.8, gt=0, le=2)  # Table 2: 0.8
    views_per_block: int = Field(default=1, ge=1)
    view_blur_lenslets: float = Field(default=0.0, ge=0)  # Gaussian σ on each particle view before MART
    geometry_tol_px: float = Field(default=0.05, gt=0)  # allowed non-affinity of the calibration per slice
    windows: list[int] = [64, 48, 32, 32]  # Table 2: 3D PIV windows per pass, voxels
    overlaps: list[int] = [32, 24, 16, 16]

    @model_validator(mode="after")
    def _passes(self):
        if len(self.windows) != len(self.overlaps):
            raise ValueError("windows and overlaps need one value per pass each")
        return self


class FsiCfg(_Strict):
    phase_bins: int = Field(default=4, ge=1)
    trace_x_over_l: float = 0.75  # chordwise position of the time trace (x = x0 + x/L · L)
    trace_y_mm: float = 0.0
    continuity: bool = False  # also estimate w = −∫ ∂u/∂x dz (∂v/∂y = 0)


class OutputCfg(_Strict):
    dir: str = "runs/default"  # relative to the current directory
    vtk: bool = True
    figures: bool = True


class RunConfig(_Strict):
    seed: int = 0
    input: InputCfg = InputCfg()
    calibration: CalibrationCfg = CalibrationCfg()
    separation: SeparationCfg = SeparationCfg()
    views: ViewsCfg = ViewsCfg()
    surface: SurfaceCfg = SurfaceCfg()
    flow: FlowCfg = FlowCfg()
    fsi: FsiCfg = FsiCfg()
    output: OutputCfg = OutputCfg()


def load_run_config(path: str | Path | None = None) -> tuple[RunConfig, Path, str]:
    """Load and validate a run config (default: ``configs/default_run.toml``).

    Returns (config, its folder for relative paths, its text)."""
    path = Path(path) if path is not None else DEFAULT_RUN
    cfg = validate(RunConfig, load_toml(path), str(path))
    return cfg, path.resolve().parent, path.read_text()


def resolve(base: Path, p: str | None) -> Path | None:
    """A config path relative to the config's folder (absolute paths unchanged)."""
    if p is None:
        return None
    q = Path(p).expanduser()
    return q if q.is_absolute() else base / q


def stage_hash(*parts) -> str:
    """Short SHA-256 of the JSON-able parts that decide a stage's result."""
    import json

    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]
