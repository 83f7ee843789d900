"""Synthetic scenes with ground truth: particles, speckled plates and flags, vortex rings,
plate motions, calibration targets, the sensor model, and the `lffsi synth` data-set writer.

A notebook writes a data set with ``synth.write_dataset(synth.SynthConfig(sensor={...}), "data/")``.
"""

from lffsi_jax.synth._config import SynthConfig, build_camera, load_synth_config
from lffsi_jax.synth._dataset import write_dataset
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
from lffsi_jax.synth._motion import sinusoidal, trapezoidal, trapezoidal_period
from lffsi_jax.synth._sensor import SensorPattern, dark_subtracted, sensor_pattern, sensor_readout
from lffsi_jax.synth._surfaces import Flag, Plate, plate_normal
from lffsi_jax.synth._textures import DotGridTexture, SpeckleTexture, UniformTexture

__all__ = [
    "DotGridTexture",
    "Flag",
    "Plate",
    "SensorPattern",
    "SpeckleTexture",
    "SynthConfig",
    "UniformFlow",
    "UniformTexture",
    "VortexRing",
    "advect",
    "build_camera",
    "dark_subtracted",
    "enter_through_inflow",
    "load_synth_config",
    "particle_count",
    "plate_normal",
    "random_particles",
    "render_components",
    "sensor_pattern",
    "sensor_readout",
    "sinusoidal",
    "trapezoidal",
    "trapezoidal_period",
    "visible_particles",
    "wrap_into",
    "write_dataset",
]
