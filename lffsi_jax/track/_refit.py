"""The covariance a finished particle fit would carry under other ``LocateSettings`` (e.g.
another ``covariance`` kind), at its parameters and in its own scene, without fitting again:
the kinds compared on one set of fits (``benchmarks/ptv_cover.py``, the coverage tests)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from lffsi_jax.track._fit import _all_st, _finish, _scales, _start
from lffsi_jax.track._particles import ParticleFit, duplicates
from lffsi_jax.track._settings import LocateSettings


def refit_covariance(
    views: Float[ArrayLike, "K T S"],
    uv: Float[ArrayLike, "K 2"],
    projector,
    xyz0: Float[ArrayLike, "N 3"],
    fit: ParticleFit,
    settings: LocateSettings,
    *,
    resample: int = 1,
) -> Float[ArrayLike, "N 3 3"]:
    """The position covariance (mm²) ``refine_particles(views, uv, projector, xyz0, …)`` gives
    ``fit`` under ``settings`` (e.g. another ``covariance`` kind), at the fit's parameters,
    without fitting again (single fits: ``settings.cluster`` 1)."""
    v, uv, xyz0 = jnp.asarray(views), jnp.asarray(uv), jnp.asarray(xyz0)
    _, i_ref = _start(v, uv, projector, xyz0, None, settings, int(resample))
    return _covariance_at(v, uv, projector, xyz0, i_ref, fit, settings, int(resample))


@eqx.filter_jit
def _covariance_at(views, uv, projector, xyz0, i_ref, fit, settings, resample):
    scales = jax.vmap(lambda p, i: _scales(projector, uv, p, resample, i, settings.sigma_px))(
        xyz0, i_ref
    )
    dup = duplicates(_all_st(projector, uv, xyz0, resample), i_ref)
    q = jnp.concatenate([fit.xyz, fit.intensity[:, None], fit.sigma_px[:, None]], axis=1)
    return _finish(q, views, uv, projector, scales, settings, resample, dup, None).covariance
