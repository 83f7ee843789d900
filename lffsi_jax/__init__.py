"""lffsi_jax: single-camera light-field fluid-structure interaction diagnostics in JAX.

Stages (one subpackage each): ``optics`` (differentiable plenoptic camera), ``synth``
(synthetic scenes), ``lightfield`` (white image → lenslet grid → perspective views), ``calib``
(DLFC calibration and triangulation), ``separate`` (POD), ``correlate`` (2D/3D correlation and
PIV), ``structure`` (disparity bundling, surfaces), ``flow`` (MART, 3D PIV), ``fsi``
(recomposition), ``io`` (files).

``use_host_cores()`` (before the first JAX array) splits JAX's CPU into one device per core, so
the per-view and per-window loops run on every core; the ``lffsi`` command does it itself.
"""

from lffsi_jax import calib, correlate, flow, fsi, lightfield, optics, separate, structure, synth
from lffsi_jax._devices import use_host_cores
from lffsi_jax._version import __version__

__all__ = [
    "__version__",
    "calib",
    "correlate",
    "flow",
    "fsi",
    "lightfield",
    "optics",
    "separate",
    "structure",
    "synth",
    "use_host_cores",
]
