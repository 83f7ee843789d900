"""Synthetic scenes with ground truth: particles, speckled plates and flags, vortex rings,
plate motions, calibration targets, the sensor model, and the `lffsi synth` data-set writer.

A notebook writes a data set with ``synth.write_dataset(synth.SynthConfig(sensor={...}), "data/")``.
The writer and its config (``SynthConfig``, ``load_synth_config``, ``build_camera``,
``write_dataset``) load on first use, so the pure scene code imports no file I/O.
"""

from importlib import import_module

from lffsi_jax.synth._flows import VortexRing, advect, particle_count, random_particles, wrap_into
from lffsi_jax.synth._frames import render_components, visible_particles
from lffsi_jax.synth._motion import sinusoidal, trapezoidal, trapezoidal_period
from lffsi_jax.synth._sensor import SensorPattern, dark_subtracted, sensor_pattern, sensor_readout
from lffsi_jax.synth._surfaces import Flag, Plate, plate_normal
from lffsi_jax.synth._textures import DotGridTexture, SpeckleTexture, UniformTexture

_WRITER = {
    "SynthConfig": "_config",
    "load_synth_config": "_config",
    "build_camera": "_config",
    "write_dataset": "_dataset",
}

__all__ = [
    "DotGridTexture",
    "Flag",
    "Plate",
    "SensorPattern",
    "SpeckleTexture",
    "SynthConfig",
    "UniformTexture",
    "VortexRing",
    "advect",
    "build_camera",
    "dark_subtracted",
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


def __getattr__(name):
    if name in _WRITER:
        return getattr(import_module(f"lffsi_jax.synth.{_WRITER[name]}"), name)
    raise AttributeError(f"module 'lffsi_jax.synth' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
