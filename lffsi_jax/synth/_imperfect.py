"""The true camera of a synthetic data set: the nominal camera with the imperfections a lab does
not know (array rotation, lenslet jitter, missing and dim lenslets, main-lens distortion,
natural vignetting), drawn reproducibly from the data set's seed."""

from __future__ import annotations

import math

import numpy as np

from lffsi_jax._types import FloatLike
from lffsi_jax.optics import Camera

_SALT = 0x1E45  # seed stream of the lenslet imperfections, apart from everything else


def imperfect_camera(camera: Camera, c, seed: int) -> Camera:
    """``camera`` with the imperfections of the ``[camera]`` config section ``c``; the same
    object when there are none (the default data set renders exactly as before).

    Jitter: independent Gaussian displacement of every lenslet, σ = ``c.lenslet_jitter`` pitch
    per axis, truncated at 3σ. Missing and dim lenslets: distinct random lenslets. Gain: every
    lenslet's transmission × (1 + ``c.lenslet_gain_std`` z), z standard normal truncated at 3σ,
    from its own seed stream (the other imperfections draw as without it).
    """
    lat = camera.lattice
    n, n_off = lat.n_s * lat.n_t, c.missing_lenslets + c.dim_lenslets
    if n_off > n:
        raise ValueError(
            f"camera.missing_lenslets + camera.dim_lenslets = {n_off} exceeds the {n} lenslets of "
            "the array; use fewer"
        )
    jitter = transmission = None
    if c.lenslet_jitter:
        z = np.random.default_rng([_SALT, seed, 0]).standard_normal((lat.n_t, lat.n_s, 2))
        jitter = np.clip(z, -3.0, 3.0) * c.lenslet_jitter * float(lat.pitch)
    if c.missing_lenslets or c.dim_lenslets:
        pick = np.random.default_rng([_SALT, seed, 1]).choice(
            n, c.missing_lenslets + c.dim_lenslets, replace=False
        )
        transmission = np.ones(n)
        transmission[pick[: c.missing_lenslets]] = 0.0
        transmission[pick[c.missing_lenslets :]] = c.dim_transmission
        transmission = transmission.reshape(lat.n_t, lat.n_s)
    if c.lenslet_gain_std:
        z = np.random.default_rng([_SALT, seed, 2]).standard_normal((lat.n_t, lat.n_s))
        gain = 1.0 + c.lenslet_gain_std * np.clip(z, -3.0, 3.0)
        transmission = gain if transmission is None else transmission * gain
    changes = {}
    if jitter is not None or transmission is not None or c.mla_rotation_deg:
        changes["lattice"] = lat.replace(
            rotation=lat.rotation + math.radians(c.mla_rotation_deg),
            jitter=jitter,
            transmission=transmission,
        )
    if c.distortion_k1 or c.distortion_k2:
        _check_monotone(camera, c.distortion_k1, c.distortion_k2)
        changes["distortion"] = (c.distortion_k1, c.distortion_k2)
    if c.natural_vignetting:
        changes["natural_vignetting"] = True
    return camera.replace(**changes) if changes else camera


def _check_monotone(camera: Camera, k1: FloatLike, k2: FloatLike) -> None:
    """The distorted radius must grow with the radius over the sensor (else no inverse)."""
    corners = np.array(
        [
            [-0.5, -0.5],
            [camera.width_px - 0.5, camera.height_px - 0.5],
            [-0.5, camera.height_px - 0.5],
            [camera.width_px - 0.5, -0.5],
        ]
    )
    mla = np.asarray(camera.pixel_to_sensor(corners)) / float(camera.microimage_scale)
    r = np.linspace(0.0, 1.2 * np.hypot(mla[:, 0], mla[:, 1]).max(), 256)
    slope = 1 + 3 * k1 * r**2 + 5 * k2 * r**4
    if slope.min() <= 0.1:
        raise ValueError(
            f"camera.distortion_k1 = {k1}, distortion_k2 = {k2}: the distortion folds over "
            f"within r = {r[np.argmax(slope <= 0.1)]:.1f} mm of the axis (sensor reaches "
            f"{r[-1] / 1.2:.1f} mm); use smaller |k1|, |k2|"
        )
