"""Gradient-based refinement of the physical camera by reprojection least squares.

min over θ of Σ_i ‖project(camera(θ), X_i, uv_i) − st_i‖² (+ an optional microimage-pitch
term), solved with optimistix Levenberg–Marquardt in float64 through the differentiable ray
model. θ is a named subset of the Camera's arrays, each scaled (relative change for lengths,
mrad for the rotation, microns for offsets) so the solver sees O(1) unknowns.

Identifiability: reprojection alone fixes s_o, s_i/pitch and s_i²·pixel_pitch/(relay·gap·pitch),
so F, M, pitch and gap are not all determined; free ``"pitch"`` only together with
``microimage_pitch_px`` (the white image's microimage pitch), otherwise keep it fixed.
``mla_focal`` does not enter the projection at all (it only sets the rendering).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from lffsi_jax._types import FloatLike
from lffsi_jax.optics import Camera, project

# name -> (getter, scale kind): "rel" = relative change, or an absolute unit
PARAMETERS = {
    "main_focal": (lambda c: c.main_focal, "rel"),
    "magnification": (lambda c: c.magnification, "rel"),
    "pitch": (lambda c: c.lattice.pitch, "rel"),
    "rotation": (lambda c: c.lattice.rotation, 1e-3),
    "offset": (lambda c: c.lattice.offset, 1e-3),
    "sensor_gap": (lambda c: c.sensor_gap, "rel"),
}
DEFAULT = ("main_focal", "magnification", "rotation", "offset", "sensor_gap")


class Refinement(NamedTuple):
    """camera: the refined camera (float64 arrays); rms_before/rms_after: 2D reprojection RMS,
    lenslets; converged: solver success; steps: LM steps; values: refined parameters by name."""

    camera: Camera
    rms_before: float
    rms_after: float
    converged: bool
    steps: int
    values: dict


def _to64(tree):
    return jax.tree.map(
        lambda a: jnp.asarray(a, jnp.float64) if eqx.is_inexact_array(a) else a, tree
    )


def refine_camera(
    camera: Camera,
    xyz,
    uv,
    st,
    *,
    params: tuple[str, ...] = DEFAULT,
    microimage_pitch_px: FloatLike | None = None,
    pitch_weight: FloatLike = 100.0,
    max_steps: int = 100,
    rtol: FloatLike = 1e-10,
    atol: FloatLike = 1e-10,
) -> Refinement:
    """Refine ``params`` of ``camera`` so that ``project`` reproduces the observations.

    Args:
        xyz: (n, 3) world points, mm; uv: (n, 2) perspectives, px; st: (n, 2) measured image
            positions, lenslets (e.g. the calibration correspondences).
        params: names from :data:`PARAMETERS`.
        microimage_pitch_px: measured microimage pitch (e.g. ``LensletGrid.pitch_px``); adds the
            residual ``pitch_weight``·(camera.pixels_per_lenslet − measured) so that ``"pitch"``
            becomes identifiable.
    """
    unknown = [p for p in params if p not in PARAMETERS]
    if unknown or not params:
        raise ValueError(f"params must be a non-empty subset of {tuple(PARAMETERS)}, got {params}")
    with jax.enable_x64(True):
        cam0 = _to64(camera)
        xyz, uv, st = (jnp.asarray(np.asarray(a, np.float64)) for a in (xyz, uv, st))
        base = [PARAMETERS[p][0](cam0) for p in params]
        scales = [
            jnp.abs(b) if PARAMETERS[p][1] == "rel" else jnp.full_like(b, PARAMETERS[p][1])
            for p, b in zip(params, base, strict=True)
        ]

        def build(theta):
            vals = [b + s * t for b, s, t in zip(base, scales, theta, strict=True)]
            return eqx.tree_at(lambda c: [PARAMETERS[p][0](c) for p in params], cam0, vals)

        def residual(theta, _):
            cam = build(theta)
            r = (jax.vmap(project, (None, 0, 0))(cam, xyz, uv) - st).reshape(-1)
            if microimage_pitch_px is not None:
                r = jnp.concatenate(
                    [r, pitch_weight * (cam.pixels_per_lenslet - microimage_pitch_px)[None]]
                )
            return r

        theta0 = [jnp.zeros_like(b) for b in base]
        sol = _solve(residual, theta0, max_steps, rtol, atol)
        cam = build(sol.value)
        rms = lambda c: float(  # noqa: E731
            jnp.sqrt(jnp.mean(jnp.sum((jax.vmap(project, (None, 0, 0))(c, xyz, uv) - st) ** 2, -1)))
        )
        values = {p: np.asarray(PARAMETERS[p][0](cam)) for p in params}
        return Refinement(
            cam,
            rms(cam0),
            rms(cam),
            bool(sol.result == optx.RESULTS.successful),
            int(sol.stats["num_steps"]),
            values,
        )


@eqx.filter_jit
def _solve(residual, theta0, max_steps, rtol, atol):
    return optx.least_squares(
        residual,
        optx.LevenbergMarquardt(rtol=rtol, atol=atol),
        theta0,
        max_steps=max_steps,
        throw=False,
    )
