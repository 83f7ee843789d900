"""Validated configuration of ``lffsi run``: inputs, every algorithm parameter (the paper's
tables as defaults), outputs. Unknown keys are errors naming the file and the key."""

from __future__ import annotations

import hashlib
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from lffsi_jax.io._validation import load_toml, validate


def builtin_config(name: str) -> Path:
    """Path of a config shipped with the package (``lffsi_jax/configs/NAME``, package data)."""
    path = Path(str(resources.files("lffsi_jax") / "configs" / name))
    if not path.is_file():
        raise FileNotFoundError(
            f"{name}: no such built-in config (the package data of lffsi_jax/configs/)"
        )
    return path


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Passes(_Strict):
    """A section with per-pass ``windows`` and ``overlaps`` lists (surface, flow)."""

    @model_validator(mode="after")
    def _passes(self):
        if (
            self.windows is not None
            and self.overlaps is not None
            and len(self.windows) != len(self.overlaps)
        ):
            raise ValueError("windows and overlaps need one value per pass each")
        return self


class InputCfg(_Strict):
    """Either ``synthetic`` (a ``lffsi synth`` TOML, relative to this config) or real data paths."""

    synthetic: str | None = None
    n_frames: int | None = Field(default=None, ge=2)  # override the synthetic case's frame count
    frames: str | None = None  # folder of raw 16-bit TIFF frames
    white: str | None = None
    dark: str | None = None
    target: str | None = None  # target.toml
    camera: str | None = None  # camera.toml
    frame_rate_hz: float | None = Field(
        default=None, gt=0
    )  # real data (synthetic: from its config)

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
    order: Literal[3, 4, "auto"] = "auto"  # DLFC polynomial order (auto: by held-out dots)
    z_order: int | None = Field(
        default=None, ge=0
    )  # extra depth terms (None: `lffsi calibrate`'s default)
    uv_radius: float | None = Field(default=None, ge=1)  # perspectives used for the fit, px


class SeparationCfg(_Strict):
    modes: int | Literal["auto"] = "auto"
    rule: Literal["mendez", "knee", "energy"] = "knee"
    method: Literal["auto", "snapshots", "rsvd"] = "auto"
    power_iters: int = Field(default=1, ge=0)  # rSVD: power_iters + 2 passes (block Krylov)
    # robust: surface modes from particle-free frames, particle mean restored, soft threshold
    algorithm: Literal["robust", "pod"] = "robust"
    iterations: int = Field(default=3, ge=0)  # robust re-estimations of the modes (1 pass each)
    threshold: float = Field(default=1.0, ge=0)  # particle soft threshold, × per-pixel noise σ


class ViewsCfg(_Strict):
    # integer perspectives with u²+v² ≤ r², px (4: 49 views); default: the calibration's own views
    uv_radius: float | None = Field(default=None, ge=1)


class SurfaceCfg(_Passes):
    windows: list[int] | None = (
        None  # disparity windows per pass, px (default: the library's, fitting the views)
    )
    overlaps: list[int] | None = None  # default: half the windows
    snr: float = Field(default=4.0, ge=0)  # minimum correlation peak ratio
    ransac_threshold: float = Field(default=0.2, gt=0)  # microlens units
    grid_mm: float = Field(default=0.5, gt=0)  # spacing of the gridded height map
    snr_exclusion: int | None = Field(
        default=None, ge=1
    )  # peak-ratio exclusion half-width, px (default: window/4)
    min_inliers: int = Field(default=8, ge=2)  # fewest RANSAC inlier views of a point
    min_inlier_fraction: float = Field(default=0.5, ge=0, le=1)
    min_texture: float = Field(
        default=0.1, ge=0
    )  # smallest window texture (~1 typical; 0 disables)
    outlier_threshold: float = Field(
        default=2.0, ge=0
    )  # point-vs-neighbour-plane outlier test (0 disables)
    icgn: bool = False  # refine every disparity by IC-GN (removes the multipass bias; ≈ 3× slower)
    z_range_mm: tuple[float, float] | None = (
        None  # where the structure can be; points outside are dropped
    )
    view_kernel: Literal["gaussian", "bilinear"] = (
        "gaussian"  # view sampling (lightfield.perspective_views)
    )
    max_sigma_z_mm: float = Field(
        default=1.0, gt=0
    )  # drop points with a larger 1σ depth uncertainty

    @field_validator("z_range_mm")
    @classmethod
    def _ordered(cls, v):
        if v is not None and not v[0] < v[1]:
            raise ValueError(f"{list(v)} must be [lower, upper] with lower < upper")
        return v


class FlowCfg(_Passes):
    """None: the library's default (``flow.flow_settings``: what follows from the calibration)."""

    volume_mm: tuple[float, float, float, float, float, float] | None = None  # x0 x1 y0 y1 z0 z1
    voxel_mm: float | None = Field(
        default=None, gt=0
    )  # Table 2: 0.1 mm, or the object-space lenslet if finer
    iterations: int = Field(default=8, ge=1)  # Table 2: 8
    relaxation: float = Field(default=0.8, gt=0, le=2)  # Table 2: 0.8
    views_per_block: int | None = Field(
        default=None, ge=1
    )  # default: the largest divisor of K ≤ √K
    view_blur_lenslets: float | None = Field(
        default=None, ge=0
    )  # Gaussian σ on each view (raw frames: 0.8)
    geometry_tol_px: float = Field(
        default=0.05, gt=0
    )  # allowed non-affinity of the calibration per slice
    # static background of the particle frames, per pixel over time, removed before MART: POD leaves
    # part of the structure in short sequences, which reads as zero motion (pipeline/_background.py)
    background: Literal["median", "min", "none"] = "median"
    windows: list[int] | None = (
        None  # Table 2: 64 48 32 32 voxels, halved until they fit the volume
    )
    overlaps: list[int] | None = None  # Table 2: 32 24 16 16


class FsiCfg(_Strict):
    phase_bins: int = Field(default=4, ge=1)
    trace_x_over_l: float = 0.75  # chordwise position of the time trace (x = x0 + x/L · L)
    trace_y_mm: float = 0.0
    continuity: bool = False  # also estimate w = −∫ ∂u/∂x dz (∂v/∂y = 0)


class TrackingCfg(_Strict):
    """Particle tracking after the flow (``track.reconstruct_tracks``): off by default until its
    accuracy holds (issue 16); writes ``tracks.nc`` and ``tracks.vtp`` into the run folder."""

    enabled: bool = False
    predictor: Literal["piv", "tracks"] = "piv"  # what starts new tracks: the run's PIV field
    search_radius_mm: float = Field(default=0.3, gt=0)  # from a track's polynomial prediction
    init_radius_mm: float = Field(default=0.8, gt=0)  # for tracks seen once
    fit_frames: int = Field(default=4, ge=2)  # frames behind the prediction (Shake-The-Box: 4)
    max_gap: int = Field(default=1, ge=0)  # missing frames bridged
    min_length: int = Field(default=4, ge=2)  # shorter tracks: ghosts, left out of the bins
    # the particle fit (``track.LocateSettings``); defaults for views decoded from raw frames
    threshold: float = Field(default=0.1, gt=0, lt=1)  # MART maxima above this × the maximum
    sigma_px: float = Field(default=0.4, gt=0)  # starting particle-image σ, view px
    support: float = Field(default=0.3, gt=0, le=1)  # a view's light / fitted peak to support
    min_light: float = Field(default=0.02, ge=0, lt=1)  # noise floor, fraction of a view's max
    min_separation_vox: int = Field(default=2, ge=1)  # detected maxima at least this far apart
    radius: int = Field(default=3, ge=1)  # half-size of the fitted patch, view px
    iterations: int = Field(default=20, ge=1)  # Levenberg–Marquardt steps per sweep
    sweeps: int = Field(default=8, ge=1)  # fits of every particle against the others
    min_views: int = Field(default=0, ge=0)  # support needed (0: half the views)
    pixel_area: bool = True  # model each view pixel as one lenslet's integrated light
    # 1σ: "views" (with model mismatch), "noise" (noise only), "sandwich", "cr3", "neighbours"
    covariance: Literal["views", "noise", "sandwich", "cr3", "neighbours"] = "views"
    search_samples: int = Field(default=48, ge=0)  # depth search before the fit (0: none)
    search_mm: float = Field(default=3.0, gt=0)  # its half-range along the line of sight, mm
    cluster: int = Field(default=1, ge=1)  # most overlapping particles fitted jointly (1: alone)
    cluster_px: float = Field(default=6.0, ge=0)  # images this close (view px) overlap
    outlier_sigma: float = Field(default=0.0, ge=0)  # drop track points this many σ off (0: off)
    max_intensity_ratio: float = Field(default=1.5, ge=0)  # drop fits this × the median (merged)
    split: bool = False  # ... or split them in two where a joint fit of two passes an F-test
    shake: bool = True  # new particles from the views less the known ones, fitted with them
    max_sigma_ratio: float = Field(default=0.0, ge=0)  # link no fit this × its frame's median 1σ
    bin_weights: Literal["equal", "inverse_variance"] = "equal"  # track points in a bin
    bin_statistic: Literal["mean", "median", "linear"] = "linear"  # of a bin's points (fit at c)
    max_chi2: float = Field(default=0.0, ge=0)  # bin no track whose χ² exceeds this × the median
    robust_depth: bool = False  # velocities from a robust (Tukey) fit of each track's depth
    median_test: float = Field(default=2.0, ge=0)  # bin no point failing the median test (0: off)
    # with predictor = "piv": the components whose bins the PIV field carries to the centre
    bin_guide: Literal["none", "uv", "uvw"] = "uv"


class ComputeCfg(_Strict):
    """Where the per-frame tasks run: "local" (an embedded Dask LocalCluster of ``workers``
    processes), "synchronous" (this process) or a scheduler address "tcp://host:8786"."""

    scheduler: str = "local"
    workers: int | None = Field(default=None, ge=1)  # local: default the number of cores

    @field_validator("scheduler")
    @classmethod
    def _address(cls, v):
        if v not in ("local", "synchronous") and not v.startswith(
            ("tcp://", "tls://", "ucx://", "inproc://")
        ):
            raise ValueError(
                f"{v!r} must be 'local', 'synchronous' or a scheduler "
                "address such as tcp://host:8786"
            )
        return v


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
    tracking: TrackingCfg = TrackingCfg()
    compute: ComputeCfg = ComputeCfg()
    output: OutputCfg = OutputCfg()


def load_run_config(path: str | Path | None = None) -> tuple[RunConfig, Path, str]:
    """Load and validate a run config (default: the built-in ``default_run.toml``).

    Returns (config, its folder for relative paths, its text)."""
    path = Path(path) if path is not None else builtin_config("default_run.toml")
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


def surface_settings(cfg: RunConfig, calibration):
    """The run's ``structure.SurfaceSettings`` (library defaults where the config is silent)."""
    from lffsi_jax.structure import surface_settings as make

    s = cfg.surface
    return make(
        calibration,
        uv_radius=cfg.views.uv_radius,
        view_kernel=s.view_kernel,
        z_range_mm=s.z_range_mm,
        max_sigma_z_mm=s.max_sigma_z_mm,
        windows=None if s.windows is None else tuple(s.windows),
        overlaps=None if s.overlaps is None else tuple(s.overlaps),
        snr_threshold=s.snr,
        snr_exclusion=s.snr_exclusion,
        ransac_threshold=s.ransac_threshold,
        min_inliers=s.min_inliers,
        min_inlier_fraction=s.min_inlier_fraction,
        min_texture=s.min_texture,
        outlier_threshold=s.outlier_threshold,
        icgn=s.icgn,
    )


def flow_settings(cfg: RunConfig, calibration):
    """The run's ``flow.FlowSettings`` for raw (POD-separated) frames; errors name config keys."""
    from lffsi_jax.flow import flow_settings as make

    f = cfg.flow
    try:
        return make(
            calibration,
            raw=True,
            volume_mm=f.volume_mm,
            voxel_mm=f.voxel_mm,
            uv_radius=cfg.views.uv_radius,
            iterations=f.iterations,
            relaxation=f.relaxation,
            views_per_block=f.views_per_block,
            view_blur=f.view_blur_lenslets,
            geometry_tol=f.geometry_tol_px,
            windows=None if f.windows is None else tuple(f.windows),
            overlaps=None if f.overlaps is None else tuple(f.overlaps),
        )
    except ValueError as err:
        msg = str(err)
        for key, name in (
            ("volume_mm", "flow.volume_mm"),
            ("voxel_mm", "flow.voxel_mm"),
            ("views_per_block", "flow.views_per_block"),
            ("uv_radius", "views.uv_radius"),
        ):
            msg = msg.replace(key, name)
        raise ValueError(msg) from None


def locate_settings(cfg: RunConfig):
    """The run's ``track.LocateSettings`` (the particle fit) from ``[tracking]``."""
    from lffsi_jax.track import LocateSettings

    t = cfg.tracking
    keys = ("threshold", "sigma_px", "support", "min_light", "min_separation_vox", "radius")
    keys += ("iterations", "sweeps", "min_views", "pixel_area", "covariance")
    keys += ("search_samples", "search_mm", "cluster", "cluster_px", "max_intensity_ratio")
    keys += ("split",)
    return LocateSettings(**{k: getattr(t, k) for k in keys})


def track_settings(cfg: RunConfig):
    """The run's ``track.TrackSettings`` (linking) from ``[tracking]``."""
    from lffsi_jax.track import TrackSettings

    t = cfg.tracking
    return TrackSettings(
        search_radius_mm=t.search_radius_mm,
        init_radius_mm=t.init_radius_mm,
        fit_frames=t.fit_frames,
        max_gap=t.max_gap,
        min_length=t.min_length,
        outlier_sigma=t.outlier_sigma,
        max_sigma_ratio=t.max_sigma_ratio,
        bin_weights=t.bin_weights,
        bin_statistic=t.bin_statistic,
        max_chi2=t.max_chi2,
        robust_depth=t.robust_depth,
        median_test=t.median_test,
        bin_guide=t.bin_guide,
    )


def recompose_settings(cfg: RunConfig):
    from lffsi_jax.fsi import RecomposeSettings

    return RecomposeSettings(
        cfg.surface.grid_mm,
        cfg.fsi.phase_bins,
        cfg.fsi.trace_x_over_l,
        cfg.fsi.trace_y_mm,
        cfg.fsi.continuity,
    )
