"""``camera.toml``: a plenoptic camera described by the user, loaded into ``optics.Camera``.

Required keys (extra keys are allowed)::

    [sensor]           pixel_pitch_mm, width_px, height_px, bit_depth
    [microlens_array]  lattice = "rectangular" | "hexagonal", pitch_mm, focal_length_mm
    [main_lens]        focal_length_mm, magnification (negative), f_number (optional: matched)

Optional extensions read when present: ``[sensor] offset_mm, gap_mm, relay_magnification``;
``[microlens_array] n_s, n_t, rotation_deg, offset_mm``; ``[main_lens] stop_distance_mm,
stop_diameter_mm``; ``[medium] refractive_index, gap_mm`` and ``[[layers]] thickness_mm,
refractive_index`` (flat refracting layers from the lens outwards, e.g. a window);
``[main_lens] distortion_k1`` (mm⁻²), ``distortion_k2`` (mm⁻⁴): radial distortion in the
microlens-array plane, r → r(1 + k1·r² + k2·r⁴) with r in mm from the optical axis (default 0),
and ``natural_vignetting`` (bool, default false: cos⁴ fall-off of every ray). Per-lenslet
jitter and transmission are not file keys.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import numpy as np
import tomli_w
from pydantic import BaseModel, ConfigDict, Field

from lffsi_jax.io._atomic import atomic_write_bytes
from lffsi_jax.io._validation import load_toml, validate
from lffsi_jax.optics import Camera, Lattice

Pos = Field(gt=0)


class _Allow(BaseModel):
    model_config = ConfigDict(extra="allow")


class SensorSection(_Allow):
    pixel_pitch_mm: float = Pos
    width_px: int = Pos
    height_px: int = Pos
    bit_depth: int = Field(ge=1, le=32)
    offset_mm: tuple[float, float] = (0.0, 0.0)
    gap_mm: float | None = Field(default=None, gt=0)
    relay_magnification: float = Field(default=1.0, gt=0)


class MLASection(_Allow):
    lattice: Literal["rectangular", "hexagonal"]
    pitch_mm: float = Pos
    focal_length_mm: float = Pos
    n_s: int | None = Field(default=None, gt=0)
    n_t: int | None = Field(default=None, gt=0)
    rotation_deg: float = 0.0
    offset_mm: tuple[float, float] = (0.0, 0.0)


class MainLensSection(_Allow):
    focal_length_mm: float = Pos
    magnification: float = Field(lt=0)
    f_number: float | None = Field(default=None, gt=0)
    stop_distance_mm: float = Field(default=0.0, ge=0)
    stop_diameter_mm: float = Field(default=math.inf, gt=0)
    distortion_k1: float = 0.0  # mm⁻², microlens-array plane
    distortion_k2: float = 0.0  # mm⁻⁴
    natural_vignetting: bool = False


class LayerSection(_Allow):
    thickness_mm: float = Pos
    refractive_index: float = Field(ge=1.0)


class MediumSection(_Allow):
    refractive_index: float = Field(default=1.0, ge=1.0)
    gap_mm: float = Field(default=0.0, ge=0)


class CameraFile(_Allow):
    sensor: SensorSection
    microlens_array: MLASection
    main_lens: MainLensSection
    layers: list[LayerSection] = []
    medium: MediumSection = MediumSection()


def camera_from_dict(data: dict, source: str = "camera.toml") -> Camera:
    """Build a Camera from the parsed TOML; errors name ``source`` and the key."""
    cf = validate(CameraFile, data, source)
    sen, mla, ml = cf.sensor, cf.microlens_array, cf.main_lens
    s_i = ml.focal_length_mm * (1 - ml.magnification)
    gap = mla.focal_length_mm if sen.gap_mm is None else sen.gap_mm
    scale = (s_i + gap) / s_i * sen.relay_magnification
    row = mla.pitch_mm * (math.sqrt(3) / 2 if mla.lattice == "hexagonal" else 1.0)
    extra = 0.5 if mla.lattice == "hexagonal" else 0.0
    n_s = mla.n_s or int(sen.width_px * sen.pixel_pitch_mm / (mla.pitch_mm * scale) - extra)
    n_t = mla.n_t or int(sen.height_px * sen.pixel_pitch_mm / (row * scale))
    if n_s < 1 or n_t < 1:
        raise ValueError(f"{source}: [microlens_array] pitch_mm: no whole lenslet fits the sensor")
    layers = [(lay.thickness_mm, lay.refractive_index) for lay in cf.layers]
    reduced = cf.medium.gap_mm + sum(t / n for t, n in layers)
    s_o = ml.focal_length_mm * (1 - 1 / ml.magnification)
    if reduced >= s_o:
        raise ValueError(
            f"{source}: [layers]/[medium] gap_mm: the layers reach past the focal plane "
            f"({reduced:.1f} ≥ {s_o:.1f} mm)"
        )
    lat = Lattice(
        mla.lattice, n_s, n_t, mla.pitch_mm, math.radians(mla.rotation_deg), mla.offset_mm
    )
    return Camera(
        ml.focal_length_mm,
        ml.magnification,
        lat,
        mla.focal_length_mm,
        sen.pixel_pitch_mm,
        sen.width_px,
        sen.height_px,
        f_number=ml.f_number,
        sensor_gap=sen.gap_mm,
        bit_depth=sen.bit_depth,
        sensor_offset=sen.offset_mm,
        relay=sen.relay_magnification,
        layers=layers or (),
        gap=cf.medium.gap_mm,
        n_object=cf.medium.refractive_index,
        stop_distance=ml.stop_distance_mm,
        stop_diameter=ml.stop_diameter_mm,
        distortion=(ml.distortion_k1, ml.distortion_k2)
        if (ml.distortion_k1 or ml.distortion_k2)
        else None,
        natural_vignetting=ml.natural_vignetting,
    )


def load_camera(path: str | Path) -> Camera:
    """Read ``camera.toml`` (see the module docstring for its keys)."""
    return camera_from_dict(load_toml(path), str(path))


def camera_to_dict(camera: Camera) -> dict:
    """The TOML structure of a camera (round-trips through ``camera_from_dict``, except the
    lattice's per-lenslet jitter and transmission, which have no keys)."""
    f = lambda v: float(np.asarray(v))  # noqa: E731
    lat = camera.lattice
    out = {
        "sensor": {
            "pixel_pitch_mm": f(camera.pixel_pitch),
            "width_px": camera.width_px,
            "height_px": camera.height_px,
            "bit_depth": camera.bit_depth,
            "offset_mm": [f(v) for v in camera.sensor_offset],
            "gap_mm": f(camera.sensor_gap),
            "relay_magnification": f(camera.relay),
        },
        "microlens_array": {
            "lattice": lat.kind,
            "pitch_mm": f(lat.pitch),
            "focal_length_mm": f(camera.mla_focal),
            "n_s": lat.n_s,
            "n_t": lat.n_t,
            "rotation_deg": math.degrees(f(lat.rotation)),
            "offset_mm": [f(v) for v in lat.offset],
        },
        "main_lens": {
            "focal_length_mm": f(camera.main_focal),
            "magnification": f(camera.magnification),
            "f_number": f(camera.f_number),
            "stop_distance_mm": f(camera.stop_distance),
        },
        "medium": {"refractive_index": f(camera.n_object), "gap_mm": f(camera.gap)},
    }
    if math.isfinite(f(camera.stop_diameter)):
        out["main_lens"]["stop_diameter_mm"] = f(camera.stop_diameter)
    if camera.distortion is not None:
        k1, k2 = map(f, camera.distortion)
        out["main_lens"].update(distortion_k1=k1, distortion_k2=k2)
    if camera.natural_vignetting:
        out["main_lens"]["natural_vignetting"] = True
    if camera.layers.shape[0]:
        out["layers"] = [
            {"thickness_mm": f(t), "refractive_index": f(n)} for t, n in np.asarray(camera.layers)
        ]
    return out


def save_camera(camera: Camera, path: str | Path) -> None:
    """Write ``camera.toml`` atomically."""
    atomic_write_bytes(Path(path), tomli_w.dumps(camera_to_dict(camera)).encode())


__all__ = ["CameraFile", "camera_from_dict", "camera_to_dict", "load_camera", "save_camera"]
