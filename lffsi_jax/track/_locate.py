"""The per-frame particle-location driver: candidates (MART-volume maxima or given starting
positions) → refinement against the views → ghost culling by support across views."""

from __future__ import annotations

import numpy as np

from lffsi_jax.flow import VolumeGrid
from lffsi_jax.track._detect import detect_particles
from lffsi_jax.track._fit import ParticleFit, refine_particles
from lffsi_jax.track._settings import LocateSettings


def locate_particles(
    views,
    uv,
    projector,
    settings: LocateSettings,
    *,
    volume=None,
    grid: VolumeGrid | None = None,
    xyz0=None,
    resample: int = 1,
) -> ParticleFit:
    """Particles of one frame: detected in ``volume`` (on ``grid``) or started at ``xyz0``
    ``(N, 3)`` mm, refined against ``views (K, n_t, n_s)`` seen from ``uv (K, 2)`` through
    ``projector`` (see :func:`refine_particles`); ``valid`` marks those kept after culling.

    Raises ValueError when neither (or both of) ``volume`` and ``xyz0`` are given, or
    ``volume`` comes without its ``grid``."""
    if (volume is None) == (xyz0 is None):
        raise ValueError(
            "locate_particles: give either volume= (with grid=) to detect candidates in a "
            "MART volume, or xyz0= (N, 3) mm starting positions"
        )
    if volume is not None:
        if grid is None:
            raise ValueError(
                "locate_particles: volume= needs grid= (the flow.VolumeGrid it lives on)"
            )
        xyz0 = detect_particles(volume, grid, settings)
    return refine_particles(
        views, uv, projector, np.asarray(xyz0, np.float32), settings, resample=resample
    )
