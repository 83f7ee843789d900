"""Validated configuration of a synthetic data set (``lffsi synth CONFIG``).

Unknown keys are errors; every error names the config file and the key. Every realism option
(camera imperfections, sensor pattern, sampling) is off by default.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from lffsi_jax._types import FloatLike
from lffsi_jax.io._validation import load_toml, validate
from lffsi_jax.optics import PRESETS, Camera, crop
from lffsi_jax.synth._imperfect import imperfect_camera


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CameraCfg(_Strict):
    preset: Literal["imperx_b6620", "phantom_veo4k"] = "imperx_b6620"
    file: str | None = None  # a camera.toml instead of a preset (relative to the config)
    lattice: Literal["rectangular", "hexagonal"] | None = None  # imperx preset only
    magnification: float | None = Field(default=None, lt=0)  # phantom preset only
    crop: tuple[int, int] | None = None  # lenslets (n_s, n_t) around the axis
    # design (in camera.toml): microimage pitch in px; sets the pixel pitch (e.g. 11.5, 14.03)
    pixels_per_lenslet: float | None = Field(default=None, gt=2)
    # imperfections of the true camera (rendered; in camera.toml only if output.camera = "true")
    mla_rotation_deg: float = Field(default=0.0, ge=-10, le=10)  # array rotation about the axis
    lenslet_jitter: float = Field(default=0.0, ge=0, le=0.08)  # σ of optical centres, × pitch
    missing_lenslets: int = Field(default=0, ge=0)  # lenslets with transmission 0
    dim_lenslets: int = Field(default=0, ge=0)  # lenslets with transmission dim_transmission
    dim_transmission: float = Field(default=0.5, gt=0, lt=1)
    # per-lens transmission × (1 + σ z), z standard normal truncated at 3σ (a real array varies
    # by several per cent from lens to lens: coating, vignetting, dust); 0: every lens alike
    lenslet_gain_std: float = Field(default=0.0, ge=0, le=0.3)
    distortion_k1: float = 0.0  # mm⁻²: r → r(1 + k1 r² + k2 r⁴) at the microlens array, r in mm
    distortion_k2: float = 0.0  # mm⁻⁴
    natural_vignetting: bool = False  # cos⁴ fall-off of every ray behind the main lens


class SequenceCfg(_Strict):
    n_frames: int = Field(default=10, ge=1)
    frame_rate_hz: float = Field(default=100.0, gt=0)
    seed: int = 0
    # another draw of the readout noise and the rays of every image (white, dark, target,
    # frames), the scene, camera and fixed pattern still those of ``seed``; None: ``seed``'s
    noise_seed: int | None = None


class ParticlesCfg(_Strict):
    density_ppm: float = Field(default=0.053, ge=0)
    volume_mm: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] = (
        (-20.0, 20.0),
        (-20.0, 20.0),
        (-12.0, 12.0),
    )
    counts: float = Field(default=20000.0, gt=0)  # total light of one particle, counts
    rays: int = Field(default=64, ge=1)
    diameter_mm: float = Field(default=0.0, ge=0)
    kernel: Literal["bilinear", "gaussian"] = "bilinear"
    sampling: Literal["stratified", "random"] = "stratified"  # aperture pattern of each particle
    # fraction of the particles that stay where they were seeded (stuck on a wall/window): a
    # particle image with a temporal mean that POD mode 1 absorbs; 0 (default): all advected
    static_fraction: float = Field(default=0.0, ge=0, le=1)
    # a particle that leaves volume_mm: "inflow" (default) is replaced by one entering through the
    # faces where the flow comes in (the seeding stays uniform); "wrap" re-enters it periodically
    # on the opposite face (exact for a uniform flow; a vortex ring's core then collects particles)
    boundary: Literal["inflow", "wrap"] = "inflow"


class FlowCfg(_Strict):
    kind: Literal["vortex_ring", "uniform", "none"] = "vortex_ring"
    center_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    radius_mm: float = Field(default=8.0, gt=0)
    core_mm: float = Field(default=2.5, gt=0)
    circulation_mm2: float = 20.0  # mm²/frame
    displacement_mm: tuple[float, float, float] = (0.3, 0.0, 0.0)  # kind = "uniform", mm/frame


class SurfaceCfg(_Strict):
    kind: Literal["plate", "flag", "none"] = "plate"
    z_mm: float = 15.0
    tilt_deg: float = Field(default=0.0, gt=-80, lt=80)
    half_size_mm: float = Field(default=1e9, gt=0)
    motion: Literal["static", "sinusoidal", "trapezoidal"] = "sinusoidal"
    z_min_mm: float = 12.0
    z_max_mm: float = 18.0
    frequency_hz: float = Field(default=10.0, gt=0)
    v_max_mm_s: float = Field(default=10.0, gt=0)
    a_max_mm_s2: float = Field(default=35.0, gt=0)
    speckle_microlenses: tuple[float, float] = (5.0, 9.0)  # dot diameters, microlens units
    fill: float = Field(default=0.6, gt=0, le=1)
    background: float = Field(default=0.1, ge=0)
    counts: float = Field(default=2000.0, gt=0)  # surface radiance 1 → counts
    samples_per_pixel: int = Field(default=16, ge=1)
    sampling: Literal["quasi", "random", "grid"] = "quasi"  # pixel-ray pattern (frames and white)
    # flag
    x_le_mm: float = -22.0
    length_mm: float = Field(default=44.5, gt=0)
    width_mm: float = Field(default=38.1, gt=0)
    amplitude_mm: float = 2.5
    wavelength_mm: float = Field(default=60.0, gt=0)

    @model_validator(mode="after")
    def _range(self):
        if self.motion != "static" and not self.z_min_mm < self.z_max_mm:
            raise ValueError("z_min_mm must be below z_max_mm")
        n = self.samples_per_pixel
        if self.sampling == "grid" and round(n**0.5) ** 2 != n:
            raise ValueError(
                f"sampling = 'grid' needs a square samples_per_pixel (4, 9, 16, …), "
                f"got {self.samples_per_pixel}"
            )
        return self


class TargetCfg(_Strict):
    enabled: bool = True
    pitch_mm: float = Field(default=1.0, gt=0)
    dot_diameter_mm: float = Field(default=0.45, gt=0)
    depths_mm: list[float] = [-20.0, -15.0, -10.0, -5.0, 0.0, 5.0, 10.0, 15.0, 20.0]
    counts: float = Field(default=2500.0, gt=0)
    samples_per_pixel: int = Field(default=16, ge=1)
    # variants of the target and of what its file says (all off by default)
    dots: Literal["bright", "dark"] = "bright"  # dark: dots at `background` on a white card
    background: float = Field(default=0.05, ge=0, le=1)  # card radiance (dots 1); 0: exactly black
    half_size_mm: float | None = Field(default=None, gt=0)  # finite card: dots at |x|, |y| ≤ this
    missing_fraction: float = Field(default=0.0, ge=0, le=0.5)  # dots left out (never the origin)
    rotation_deg: float = Field(default=0.0, ge=-40, le=40)  # grid rotation in the target plane
    tilt_deg: float = Field(default=0.0, gt=-30, lt=30)  # card tilt about y (z grows with x)
    # target.toml says dot diameter × (1 + diameter_error), the dots are rendered at the true one
    diameter_error: float = Field(default=0.0, gt=-0.5, lt=1)
    z_errors_mm: list[float] = []  # per depth: target.toml z = rendered z + this (empty: exact)

    @model_validator(mode="after")
    def _z_errors(self):
        if self.z_errors_mm and len(self.z_errors_mm) != len(self.depths_mm):
            raise ValueError(
                f"z_errors_mm needs one value per depth ({len(self.depths_mm)}), "
                f"got {len(self.z_errors_mm)}; leave it empty for exact depths"
            )
        return self


class SensorCfg(_Strict):
    white_counts: float = Field(default=3000.0, gt=0)
    read_noise_counts: float = Field(default=2.0, ge=0)
    electrons_per_count: float = Field(default=1.0, ge=0)  # 0 disables shot noise
    dark_offset_counts: float = Field(default=10.0, ge=0)  # black level; 0: background clips at 0
    vignetting_stop_distance_mm: float = Field(default=0.0, ge=0)
    vignetting_stop_diameter_mm: float | None = Field(default=None, gt=0)
    gain: float = Field(default=1.0, gt=0)  # analog gain on signal and read noise (not black level)
    saturation_counts: int | None = Field(default=None, ge=1)  # white clip, counts (≤ 2^bits − 1)
    prnu_percent: float = Field(default=0.0, ge=0, le=50)  # σ of the per-pixel gain, %
    dsnu_counts: float = Field(default=0.0, ge=0)  # σ of the per-pixel dark offset, counts
    column_offset_counts: float = Field(default=0.0, ge=0)  # σ of per-column offsets, counts
    row_offset_counts: float = Field(default=0.0, ge=0)  # σ of per-row offsets, counts
    hot_pixel_fraction: float = Field(default=0.0, ge=0, le=0.1)  # stuck at the saturation level
    dead_pixel_fraction: float = Field(default=0.0, ge=0, le=0.1)  # read 0
    # write every image as raw − one dark frame (its own noise; dark.tif all zeros), this dtype
    dark_subtraction: Literal["none", "float32", "int16"] = "none"
    white_samples_per_pixel: int = Field(default=32, ge=1)  # rays per pixel of white.tif


class OutputCfg(_Strict):
    components: bool = True  # noise-free particle-only and surface-only frames in truth/
    truth_grid_mm: float = Field(default=1.0, gt=0)  # spacing of the gridded truth fields
    camera: Literal["nominal", "true"] = "nominal"  # camera.toml: what a lab knows, or the truth


class SynthConfig(_Strict):
    camera: CameraCfg = CameraCfg()
    sequence: SequenceCfg = SequenceCfg()
    particles: ParticlesCfg | None = ParticlesCfg()
    flow: FlowCfg = FlowCfg()
    surface: SurfaceCfg = SurfaceCfg()
    target: TargetCfg = TargetCfg()
    sensor: SensorCfg = SensorCfg()
    output: OutputCfg = OutputCfg()

    @model_validator(mode="after")
    def _white_grid(self):
        n = self.sensor.white_samples_per_pixel
        if self.surface.sampling == "grid" and round(n**0.5) ** 2 != n:
            raise ValueError(
                f"surface.sampling = 'grid' also draws white.tif: sensor."
                f"white_samples_per_pixel must be a square (16, 36, …), got {n}"
            )
        return self


def load_synth_config(path: str | Path) -> SynthConfig:
    """Read and validate a synthetic-case TOML; errors name the file and the key."""
    return validate(SynthConfig, load_toml(path), str(path))


def build_camera(cfg: SynthConfig, base: Path | None = None, *, nominal: bool = False) -> Camera:
    """The camera of a synthetic config: a preset (optionally cropped) or a camera file.

    Returns the true camera that renders the data set (with the ``[camera]`` imperfections,
    drawn from ``sequence.seed``), or with ``nominal`` the camera a lab would describe (design
    values only: preset or file, pixels per lenslet, stop, crop). ``base``: folder that a relative
    ``camera.file`` is read from.
    """
    cam = _nominal_camera(cfg, base)
    return cam if nominal else imperfect_camera(cam, cfg.camera, cfg.sequence.seed)


def _nominal_camera(cfg: SynthConfig, base: Path | None) -> Camera:
    c = cfg.camera
    if c.file is not None:
        from lffsi_jax.io.camera_file import load_camera

        path = Path(c.file) if base is None or Path(c.file).is_absolute() else base / c.file
        cam = load_camera(path)
    elif c.preset == "imperx_b6620":
        cam = PRESETS[c.preset](c.lattice or "rectangular")
    else:
        cam = PRESETS[c.preset](c.magnification or -0.5)
    if cfg.sensor.vignetting_stop_diameter_mm is not None:
        cam = _with_stop(
            cam, cfg.sensor.vignetting_stop_distance_mm, cfg.sensor.vignetting_stop_diameter_mm
        )
    if c.pixels_per_lenslet is not None:  # same lenslets, a sensor of this pixel pitch under them
        pp = cam.lattice.pitch * cam.microimage_scale * cam.relay / c.pixels_per_lenslet
        cam = crop(cam.replace(pixel_pitch=pp), *(c.crop or (cam.lattice.n_s, cam.lattice.n_t)))
    elif c.crop is not None:
        cam = crop(cam, *c.crop)
    top = 2**cam.bit_depth - 1
    if cfg.sensor.saturation_counts is not None and cfg.sensor.saturation_counts > top:
        raise ValueError(
            f"sensor.saturation_counts = {cfg.sensor.saturation_counts} exceeds the "
            f"camera's {cam.bit_depth}-bit range ({top}); give at most {top}"
        )
    return cam


def _with_stop(cam: Camera, distance: FloatLike, diameter: FloatLike) -> Camera:
    import equinox as eqx
    import jax.numpy as jnp

    return eqx.tree_at(
        lambda m: (m.stop_distance, m.stop_diameter),
        cam,
        (jnp.asarray(distance, float), jnp.asarray(diameter, float)),
    )
