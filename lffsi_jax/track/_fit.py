"""Particle refinement by analysis-by-synthesis: each particle's 3D position (mm), intensity
and image σ (view px) are fitted by Levenberg–Marquardt (``optimistix``) to the measured
perspective views on a fixed patch per view, through any ``flow.Projector`` (the exact ray
model or a calibration's DLFC).

Overlaps are handled Shake-The-Box style: in each of ``settings.sweeps`` sweeps every
particle is fitted (all at once, vmapped) against the measured views minus the rendering of
all *other* particles at their current parameters. The fit works in scaled parameters (one
unit = one view pixel of image motion, per axis; intensity and σ relative to their start), so
the damping treats every parameter alike. The covariance of the position is
``(JᵀJ)⁻¹ · s²`` from the Jacobian at the solution, with ``s²`` the residual variance of the
patch (``m − 5`` degrees of freedom), in mm².
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from lffsi_jax.track._model import gaussian, inside, patch_pixels, project_views, render, sample
from lffsi_jax.track._settings import LocateSettings

_RTOL = _ATOL = 1e-5  # LM stops when a step moves < 1e-5 px (scaled units) and f stalls


class ParticleFit(eqx.Module):
    """Fitted particles of one frame.

    xyz: ``(N, 3)`` position, mm. intensity: ``(N,)`` integrated image intensity per view
    (view units × px²). sigma_px: ``(N,)`` image σ, view px. covariance: ``(N, 3, 3)`` of the
    position, mm². residual: ``(N,)`` RMS of the final patch residual, view units.
    support: ``(N,)`` number of views with measured light at the projection. valid: ``(N,)``
    support in ≥ the required views, positive intensity, finite position and covariance.
    """

    xyz: Float[Array, "N 3"]
    intensity: Float[Array, " N"]
    sigma_px: Float[Array, " N"]
    covariance: Float[Array, "N 3 3"]
    residual: Float[Array, " N"]
    support: Int[Array, " N"]
    valid: Bool[Array, " N"]

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def std(self) -> Float[Array, "N 3"]:
        """1σ uncertainty of x, y, z, mm."""
        return jnp.sqrt(jnp.diagonal(self.covariance, axis1=-2, axis2=-1))


def _scales(projector, uv, xyz, resample):
    """mm of motion per view pixel of image motion along x, y, z (RMS over the views)."""
    jac = jax.jacfwd(lambda p: project_views(projector, uv, p, resample))(xyz)  # (K, 2, 3)
    return 1.0 / jnp.maximum(jnp.sqrt(jnp.mean(jnp.sum(jac**2, axis=1), axis=0)), 1e-6)


def _residual_fn(projector, uv, resample, pix, mask, data, xyz, scale, i0, s0):
    """Scaled parameters ``y (5,)`` → patch residual (model − data) / peak, ``(K·W²,)``."""
    peak = i0 / (2 * jnp.pi * s0**2)

    def fn(y, _):
        st = project_views(projector, uv, xyz + y[:3] * scale, resample)
        model = gaussian(pix, st[:, None, :], i0 * y[3], s0 * y[4])
        return ((model - data) * mask).ravel() / peak

    return fn


def _patches(views, total, st, inten, sig, radius):
    """Pixels, in-view mask and data (measured minus the other particles) of one particle."""
    pix = patch_pixels(st, radius)
    mask = inside(pix, views.shape[1:])
    own = gaussian(pix, st[:, None, :], inten, sig) * mask
    return pix, mask, sample(views, pix) - sample(total, pix) + own


def _all_st(projector, uv, xyz, resample):
    return jax.vmap(lambda p: project_views(projector, uv, p, resample))(xyz)


def _sweep(state, views, uv, projector, scales, settings: LocateSettings, resample: int):
    xyz, inten, sig = state
    st = _all_st(projector, uv, xyz, resample)
    total = render(st, inten, sig, views.shape[1:], settings.radius)
    solver = optx.LevenbergMarquardt(rtol=_RTOL, atol=_ATOL)
    y0 = jnp.asarray([0.0, 0.0, 0.0, 1.0, 1.0], jnp.float32)

    def one(p, st_p, i_p, s_p, scale):
        pix, mask, data = _patches(views, total, st_p, i_p, s_p, settings.radius)
        fn = _residual_fn(projector, uv, resample, pix, mask, data, p, scale, i_p, s_p)
        y = optx.least_squares(fn, solver, y0, max_steps=settings.iterations, throw=False).value
        return p + y[:3] * scale, i_p * y[3], jnp.abs(s_p * y[4])

    return jax.vmap(one)(xyz, st, inten, sig, scales)


def _finish(state, views, uv, projector, scales, settings: LocateSettings, resample: int):
    """Covariance, residual and support of the particles at their final parameters."""
    xyz, inten, sig = state
    st = _all_st(projector, uv, xyz, resample)
    total = render(st, inten, sig, views.shape[1:], settings.radius)
    vmax = jnp.max(views, axis=(1, 2))
    need = settings.views_needed(views.shape[0])

    def one(p, st_p, i_p, s_p, scale):
        pix, mask, data = _patches(views, total, st_p, i_p, s_p, settings.radius)
        fn = _residual_fn(projector, uv, resample, pix, mask, data, p, scale, i_p, s_p)
        y = jnp.asarray([0.0, 0.0, 0.0, 1.0, 1.0], jnp.float32)
        r = fn(y, None)
        jac = jax.jacfwd(fn)(y, None)  # (m, 5), scaled units
        m = jnp.sum(mask)
        s2 = jnp.sum(r**2) / jnp.maximum(m - 5.0, 1.0)
        cov_y = jnp.linalg.inv(jac.T @ jac)[:3, :3] * s2
        cov = cov_y * scale[:, None] * scale[None, :]
        peak = i_p / (2 * jnp.pi * s_p**2)
        own = data[:, data.shape[1] // 2]  # at the projection, the other particles removed
        ok = (mask[:, mask.shape[1] // 2] > 0) & (own >= settings.support * peak)
        ok = ok & (own >= settings.min_light * vmax)
        support = jnp.sum(ok.astype(jnp.int32))
        rms = jnp.sqrt(jnp.sum(r**2) / jnp.maximum(m, 1.0)) * peak
        finite = jnp.all(jnp.isfinite(p)) & jnp.all(jnp.isfinite(cov))
        bright = peak >= settings.min_light * jnp.max(vmax)
        valid = (support >= need) & bright & finite & jnp.all(jnp.diagonal(cov) > 0)
        return cov, rms, support, valid

    cov, rms, support, valid = jax.vmap(one)(xyz, st, inten, sig, scales)
    return ParticleFit(xyz, inten, sig, cov, rms, support, valid)


@eqx.filter_jit
def _refine(views, uv, projector, xyz0, intensity0, settings: LocateSettings, resample: int):
    scales = jax.vmap(lambda p: _scales(projector, uv, p, resample))(xyz0)
    sig0 = jnp.broadcast_to(settings.sigma_px, xyz0.shape[:1])
    if intensity0 is None:  # median over the views of the light at the projection × 2πσ²
        st = _all_st(projector, uv, xyz0, resample)
        centre = jnp.round(st).astype(jnp.int32)[:, :, None, :]
        light = jax.vmap(lambda c: sample(views, c)[:, 0])(centre)  # (N, K)
        floor = 1e-3 * jnp.max(views)
        intensity0 = jnp.maximum(jnp.median(light, axis=1), floor) * 2 * jnp.pi * sig0**2
    state = (xyz0, intensity0, sig0)
    state = lax.fori_loop(
        0,
        settings.sweeps,
        lambda _, s: _sweep(s, views, uv, projector, scales, settings, resample),
        state,
    )
    return _finish(state, views, uv, projector, scales, settings, resample)


def _as(name, a, shape_desc, ok):
    a = np.asarray(a, np.float32)
    if not ok(a):
        raise ValueError(f"refine_particles: {name} must be {shape_desc}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"refine_particles: {name} holds NaN or inf values")
    return a


def refine_particles(
    views: Float[Array, "K T S"],
    uv: Float[Array, "K 2"],
    projector,
    xyz0: Float[Array, "N 3"],
    settings: LocateSettings,
    *,
    intensity0: Float[Array, " N"] | None = None,
    resample: int = 1,
) -> ParticleFit:
    """Fit every particle's position (mm), intensity and image σ to the measured views.

    Args:
        views: measured perspective views ``(K, n_t, n_s)`` (background removed).
        uv: ``(K, 2)`` perspectives of the views, px from the microimage centre.
        projector: any ``flow.Projector`` ``(xyz (n, 3) mm, uv (2,)) -> (s, t) (n, 2)``.
        xyz0: ``(N, 3)`` starting positions, mm (e.g. :func:`detect_particles`).
        settings: :class:`LocateSettings` (σ start, patch radius, steps, sweeps, culling).
        intensity0: ``(N,)`` starting intensities; None: from the light at the projections.
        resample: view samples per lenslet along s (2 for resampled hexagonal views).

    Raises ValueError naming the argument for mismatched shapes or NaN / inf inputs.
    """
    v = _as("views", views, "(K, n_t, n_s)", lambda a: a.ndim == 3)
    k = v.shape[0]
    uv = _as("uv", uv, f"(K, 2) with K = {k} views", lambda a: a.shape == (k, 2))
    xyz0 = _as("xyz0", xyz0, "(N, 3) mm", lambda a: a.ndim == 2 and a.shape[1] == 3)
    n = xyz0.shape[0]
    if intensity0 is not None:
        intensity0 = _as("intensity0", intensity0, f"({n},)", lambda a: a.shape == (n,))
    if not isinstance(settings, LocateSettings):
        raise ValueError(
            f"refine_particles: settings must be a LocateSettings, got {type(settings).__name__}"
        )
    if int(resample) != resample or resample < 1:
        raise ValueError(f"refine_particles: resample must be an integer ≥ 1, got {resample}")
    if n == 0:
        z = np.zeros((0,), np.float32)
        return ParticleFit(
            np.zeros((0, 3), np.float32),
            z,
            z,
            np.zeros((0, 3, 3), np.float32),
            z,
            np.zeros((0,), np.int32),
            np.zeros((0,), bool),
        )
    i0 = None if intensity0 is None else jnp.asarray(intensity0)
    return _refine(
        jnp.asarray(v), jnp.asarray(uv), projector, jnp.asarray(xyz0), i0, settings, int(resample)
    )
