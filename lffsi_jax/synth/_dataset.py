"""``lffsi synth``: write a synthetic data set as a lab would record it, with its truth.

Layout of ``DIR``::

    camera.toml                 the camera (``io.camera_file`` keys): the nominal camera a lab
                                knows, or the true one with ``output.camera = "true"``
    synth.toml                  the config that made the data set
    white.tif, dark.tif         flat-field and dark frames (uint16, ``bit_depth`` range)
    target.toml, calib/z±DD.DDD.tif   dot-grid target file and its images at known depths
    frames/frame_NNNNN.tif      raw frames: particles + surface, sensor noise
    truth/truth.nc              NetCDF: particle positions per frame, surface depth/heights,
                                analytic displacement field on a grid, attributes
    truth/particles/, truth/surface/   noise-free component frames (float32), if enabled

With ``sensor.dark_subtraction`` = ``"float32"`` or ``"int16"`` every image (white, target,
frames) is written as raw − one dark frame (the same dark frame, with its own read noise, for
the whole set) in that TIFF dtype, so the background is zero-mean with negative values;
``dark.tif`` is then all zeros (what remains to subtract) and the dark frame that was
subtracted is ``truth/dark_master.tif`` (uint16).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tomli_w
import xarray as xr
from tqdm.auto import tqdm

from lffsi_jax._types import FloatLike
from lffsi_jax._version import __version__
from lffsi_jax.io._atomic import atomic_write, atomic_write_bytes
from lffsi_jax.io.camera_file import save_camera
from lffsi_jax.io.tiff import write_tiff
from lffsi_jax.optics import Camera, render_surface
from lffsi_jax.synth._config import SynthConfig, build_camera
from lffsi_jax.synth._flows import (
    UniformFlow,
    VortexRing,
    advect,
    enter_through_inflow,
    particle_count,
    random_particles,
    wrap_into,
)
from lffsi_jax.synth._frames import render_components, visible_particles
from lffsi_jax.synth._motion import sinusoidal, trapezoidal
from lffsi_jax.synth._sensor import dark_subtracted, sensor_pattern, sensor_readout
from lffsi_jax.synth._surfaces import Flag, Plate
from lffsi_jax.synth._textures import DotGridTexture, SpeckleTexture, UniformTexture
from lffsi_jax.synth._truth import realism_truth


def surface_depth(cfg: SynthConfig, t: FloatLike) -> float:
    """Plate depth (mm) at time ``t`` (s)."""
    s = cfg.surface
    if s.motion == "sinusoidal":
        return float(sinusoidal(t, s.z_min_mm, s.z_max_mm, s.frequency_hz))
    if s.motion == "trapezoidal":
        return float(trapezoidal(t, s.z_min_mm, s.z_max_mm, s.v_max_mm_s, s.a_max_mm_s2))
    return s.z_mm


def build_surface(cfg: SynthConfig, camera: Camera, t: FloatLike):
    """The surface at time ``t`` (s), or None."""
    s = cfg.surface
    if s.kind == "none":
        return None
    ml = float(camera.object_pitch)
    tex = SpeckleTexture(
        s.speckle_microlenses[0] * ml,
        s.speckle_microlenses[1] * ml,
        fill=s.fill,
        background=s.background,
        seed=cfg.sequence.seed + 1,
    )
    if s.kind == "plate":
        return Plate(surface_depth(cfg, t), tex, tilt_deg=s.tilt_deg, half_size=s.half_size_mm)
    return Flag(
        s.z_mm,
        tex,
        x_le=s.x_le_mm,
        length=s.length_mm,
        width=s.width_mm,
        amplitude=s.amplitude_mm,
        wavelength=s.wavelength_mm,
        frequency=s.frequency_hz,
        time=t,
    )


def build_flow(cfg: SynthConfig):
    f = cfg.flow
    if f.kind == "none":
        return None
    if f.kind == "uniform":
        return UniformFlow(f.displacement_mm)
    return VortexRing(f.center_mm, f.axis, f.radius_mm, f.core_mm, f.circulation_mm2)


def particle_tracks(cfg: SynthConfig, camera: Camera, key) -> np.ndarray:
    """Particle positions for every frame, shape (n_frames, n, 3), mm; the first
    ``round(static_fraction · n)`` particles keep their seeded positions."""
    p = cfg.particles
    if p is None or p.density_ppm == 0:
        return np.zeros((cfg.sequence.n_frames, 0, 3), np.float32)
    n = particle_count(p.density_ppm, camera.lattice.n_s * camera.lattice.n_t)
    pos = random_particles(key, n, p.volume_mm)
    flow = build_flow(cfg)
    if flow is None:
        step = lambda q, _: q  # noqa: E731
    elif p.boundary == "wrap":
        step = jax.jit(lambda q, _: wrap_into(advect(flow, q), p.volume_mm))
    else:
        step = jax.jit(lambda q, k: enter_through_inflow(flow, advect(flow, q), p.volume_mm, k))
    k_enter = jax.random.fold_in(key, 1)
    out = [np.asarray(pos)]
    for i in range(cfg.sequence.n_frames - 1):
        pos = step(pos, jax.random.fold_in(k_enter, i))
        out.append(np.asarray(pos))
    tracks = np.stack(out).astype(np.float32)
    n_static = int(round(p.static_fraction * n))
    if n_static:  # the first n_static of the uniformly drawn particles never move
        tracks[:, :n_static] = tracks[:1, :n_static]
    return tracks


def target_texture(cfg: SynthConfig) -> DotGridTexture:
    """The rendered dot grid of ``[target]`` (its variants: dark dots, card level, finite size,
    missing dots, rotation)."""
    t = cfg.target
    lo, hi = (t.background, 1.0) if t.dots == "bright" else (1.0, t.background)
    return DotGridTexture(
        t.pitch_mm,
        t.dot_diameter_mm,
        background=lo,
        foreground=hi,
        rotation=np.deg2rad(t.rotation_deg),
        half_size=np.inf if t.half_size_mm is None else t.half_size_mm,
        missing=t.missing_fraction,
        seed=cfg.sequence.seed + 2,
    )


def write_target(cfg: SynthConfig, camera: Camera, out: Path, key, rng, progress: bool) -> None:
    """Render the target images and write ``target.toml`` (what a lab's target file would say:
    with ``diameter_error`` / ``z_errors_mm`` it misstates the diameter / depths)."""
    t = cfg.target
    tex = target_texture(cfg)
    card = np.inf if t.half_size_mm is None else t.half_size_mm + 0.5 * t.pitch_mm
    positions = []
    for i, z in enumerate(tqdm(t.depths_mm, desc="calibration target", disable=not progress)):
        plate = Plate(z, tex, tilt_deg=t.tilt_deg, half_size=card)
        img = t.counts * render_surface(
            camera, plate, jax.random.fold_in(key, i), samples_per_pixel=t.samples_per_pixel
        )
        name = f"calib/z{z:+.3f}.tif"
        write_tiff(out / name, _readout(cfg, camera, img, rng))
        stated = float(z) + float(t.z_errors_mm[i]) if t.z_errors_mm else float(z)
        positions.append({"file": name, "z_mm": stated})
    head = {
        "kind": "dot_grid",
        "pitch_mm": t.pitch_mm,
        "dot_diameter_mm": t.dot_diameter_mm * (1.0 + t.diameter_error),
    }
    if t.dots == "dark":
        head["dots"] = "dark"
    doc = {"target": head, "positions": positions}
    atomic_write_bytes(out / "target.toml", tomli_w.dumps(doc).encode())


_DARK_SALT = 0xDA4C  # seed stream of the dark frame that dark-subtracted images lose


def _pattern(cfg: SynthConfig, camera: Camera):
    """The sensor's fixed pattern (the same for every image of the data set), or None."""
    s = cfg.sensor
    return sensor_pattern(
        (camera.height_px, camera.width_px),
        cfg.sequence.seed,
        prnu=s.prnu_percent / 100,
        dsnu=s.dsnu_counts,
        column=s.column_offset_counts,
        row=s.row_offset_counts,
        hot_fraction=s.hot_pixel_fraction,
        dead_fraction=s.dead_pixel_fraction,
    )


def _raw(cfg: SynthConfig, camera: Camera, img, rng) -> np.ndarray:
    s = cfg.sensor
    return sensor_readout(
        img,
        rng,
        bit_depth=camera.bit_depth,
        read_noise=s.read_noise_counts,
        electrons_per_count=s.electrons_per_count,
        offset=s.dark_offset_counts,
        gain=s.gain,
        saturation=s.saturation_counts,
        pattern=_pattern(cfg, camera),
    )


def _dark_master(cfg: SynthConfig, camera: Camera) -> np.ndarray:
    """The one dark frame that dark-subtracted images have lost (reproducible from the seed)."""
    rng = np.random.default_rng([_DARK_SALT, cfg.sequence.seed])
    return _raw(cfg, camera, np.zeros((camera.height_px, camera.width_px)), rng)


def _readout(cfg: SynthConfig, camera: Camera, img, rng) -> np.ndarray:
    """What the data set stores for the noise-free image ``img`` (counts)."""
    raw = _raw(cfg, camera, img, rng)
    if cfg.sensor.dark_subtraction == "none":
        return raw
    return dark_subtracted(raw, _dark_master(cfg, camera), cfg.sensor.dark_subtraction)


def _truth_grid(cfg: SynthConfig):
    vol = np.asarray(
        cfg.particles.volume_mm if cfg.particles else ((-20, 20), (-20, 20), (-12, 12)), float
    )
    h = cfg.output.truth_grid_mm
    return [np.arange(lo, hi + 1e-9, h) for lo, hi in vol]


def write_dataset(
    cfg: SynthConfig,
    out: str | Path,
    *,
    config_text: str = "",
    base: Path | None = None,
    progress: bool = True,
) -> Path:
    """Render and write the whole data set described by ``cfg`` into ``out`` (layout: module
    docstring), e.g. ``synth.write_dataset(synth.SynthConfig(sensor={"dark_offset_counts": 0}),
    "data/")``.

    Args:
        cfg: the validated config (``SynthConfig``; ``load_synth_config`` reads one from TOML).
        out: output folder (created).
        config_text: text stored as ``synth.toml`` (default: ``cfg`` as TOML).
        base: folder that a relative ``camera.file`` is read from.
        progress: progress bars.

    Returns:
        ``out`` as a Path. The images are rendered with the true camera (``build_camera``).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    camera = build_camera(cfg, base)
    seq = cfg.sequence
    key = jax.random.key(seq.seed)
    k_part, k_white, k_target, k_frames = jax.random.split(key, 4)
    rng = np.random.default_rng(seq.seed if seq.noise_seed is None else [seq.seed, seq.noise_seed])
    if seq.noise_seed is not None:  # other noise and rays, the same particles
        k_white, k_target, k_frames = jax.random.split(jax.random.fold_in(key, seq.noise_seed), 3)
    written = camera if cfg.output.camera == "true" else build_camera(cfg, base, nominal=True)
    save_camera(written, out / "camera.toml")
    atomic_write_bytes(
        out / "synth.toml",
        config_text.encode() or tomli_w.dumps(cfg.model_dump(exclude_none=True)).encode(),
    )

    white = cfg.sensor.white_counts * render_surface(
        camera,
        Plate(0.0, UniformTexture()),
        k_white,
        samples_per_pixel=cfg.sensor.white_samples_per_pixel,
        sampling=cfg.surface.sampling,
    )
    write_tiff(out / "white.tif", _readout(cfg, camera, white, rng))
    dark = _readout(cfg, camera, jnp.zeros_like(white), rng)
    if cfg.sensor.dark_subtraction != "none":
        write_tiff(out / "truth/dark_master.tif", _dark_master(cfg, camera))
        dark = np.zeros_like(dark)
    write_tiff(out / "dark.tif", dark)
    if cfg.target.enabled:
        write_target(cfg, camera, out, k_target, rng, progress)

    tracks = particle_tracks(cfg, camera, k_part)
    n_frames, dt = cfg.sequence.n_frames, 1.0 / cfg.sequence.frame_rate_hz
    p = cfg.particles
    visible = np.zeros(tracks.shape[:2], bool)
    depths = np.full(n_frames, np.nan)
    gx, gy, gz = _truth_grid(cfg)
    heights = np.full((n_frames, gy.size, gx.size), np.nan, np.float32)
    for k in tqdm(range(n_frames), desc="frames", disable=not progress):
        t = k * dt
        surface = build_surface(cfg, camera, t)
        pos = jnp.asarray(tracks[k])
        p_img, s_img = render_components(
            camera,
            jax.random.fold_in(k_frames, k),
            particles=pos if tracks.shape[1] else None,
            particle_counts=p.counts if p else 0.0,
            surface=surface,
            surface_counts=cfg.surface.counts,
            rays_per_particle=p.rays if p else 1,
            samples_per_pixel=cfg.surface.samples_per_pixel,
            particle_diameter_mm=p.diameter_mm if p else 0.0,
            kernel=p.kernel if p else "bilinear",
            particle_sampling=p.sampling if p else "stratified",
            surface_sampling=cfg.surface.sampling,
        )
        write_tiff(out / f"frames/frame_{k:05d}.tif", _readout(cfg, camera, p_img + s_img, rng))
        if cfg.output.components:
            write_tiff(out / f"truth/particles/frame_{k:05d}.tif", np.asarray(p_img, np.float32))
            write_tiff(out / f"truth/surface/frame_{k:05d}.tif", np.asarray(s_img, np.float32))
        if surface is not None:
            xy = jnp.stack(jnp.meshgrid(jnp.asarray(gx), jnp.asarray(gy)), axis=-1)
            heights[k] = np.where(
                np.asarray(surface.covers(xy)), np.asarray(surface.height(xy)), np.nan
            )
            depths[k] = float(surface.height(jnp.zeros(2)))
        if tracks.shape[1]:
            visible[k] = np.asarray(visible_particles(surface, pos)) > 0
    _write_truth(
        cfg,
        out,
        tracks,
        visible,
        depths,
        heights,
        (gx, gy, gz),
        dt,
        realism_truth(cfg, camera, _pattern(cfg, camera)),
    )
    return out


def _write_truth(cfg, out, tracks, visible, depths, heights, grid, dt, realism):
    gx, gy, gz = grid
    flow = build_flow(cfg)
    data = {
        "particle_position": (
            ("frame", "particle", "component"),
            tracks,
            {"units": "mm", "long_name": "particle centre (x, y, z)"},
        ),
        "particle_visible": (
            ("frame", "particle"),
            visible.astype(np.int8),
            {"long_name": "1 if in front of the surface"},
        ),
        "surface_depth": (
            ("frame",),
            depths,
            {"units": "mm", "long_name": "surface z on the optical axis"},
        ),
        "surface_height": (
            ("frame", "y", "x"),
            heights,
            {"units": "mm", "long_name": "surface z(x, y)"},
        ),
        **realism[0],
    }
    if flow is not None:
        pts = np.stack(np.meshgrid(gx, gy, gz, indexing="ij"), axis=-1)
        vel = np.asarray(flow.velocity(jnp.asarray(pts, jnp.float32)))
        data["displacement"] = (
            ("x", "y", "z", "component"),
            vel.astype(np.float32),
            {"units": "mm/frame", "long_name": "analytic displacement per frame"},
        )
    ds = xr.Dataset(
        data,
        coords={
            "frame": np.arange(tracks.shape[0]),
            "time": ("frame", np.arange(tracks.shape[0]) * dt, {"units": "s"}),
            "component": ["x", "y", "z"],
            "x": ("x", gx, {"units": "mm"}),
            "y": ("y", gy, {"units": "mm"}),
            "z": ("z", gz, {"units": "mm"}),
        },
        attrs={
            "software": f"lffsi_jax {__version__}",
            "frame_rate_hz": cfg.sequence.frame_rate_hz,
            "config": tomli_w.dumps(cfg.model_dump(exclude_none=True)),
            "config_sha256": hashlib.sha256(
                tomli_w.dumps(cfg.model_dump(exclude_none=True)).encode()
            ).hexdigest(),
        },
    )
    ds.attrs.update(realism[1])
    if isinstance(flow, UniformFlow):
        ds.attrs["uniform_displacement_mm_per_frame"] = list(map(float, flow.displacement))
    elif flow is not None:
        ds.attrs.update(
            {
                "vortex_center_mm": list(map(float, flow.center)),
                "vortex_axis": list(map(float, flow.axis)),
                "vortex_radius_mm": float(flow.radius),
                "vortex_core_mm": float(flow.core),
                "vortex_circulation_mm2_per_frame": float(flow.circulation),
            }
        )
    atomic_write(out / "truth" / "truth.nc", lambda tmp: ds.to_netcdf(tmp, engine="h5netcdf"))
