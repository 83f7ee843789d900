"""Multipass PIV settings as one frozen pytree: window sizes, overlaps, passes and method
choices static (they fix shapes and code paths), the median-test floats traced (a new ε or
threshold reuses the compiled PIV)."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float

from lffsi_jax.correlate._fft import WEIGHTINGS
from lffsi_jax.correlate._peak import SUBPIXEL

TABLE2_WINDOWS = (64, 48, 32, 32)  # the paper's Table 2 3D passes, voxels
TABLE2_OVERLAPS = (32, 24, 16, 16)


def _float(name: str, value, ok, need: str) -> Float[ArrayLike, ""]:
    if not isinstance(value, jax.core.Tracer):
        v = float(np.asarray(value))
        if not (np.isfinite(v) and ok(v)):
            raise ValueError(f"PIV settings: {name} must be {need}, got {v:g}")
    return jnp.asarray(value, jnp.float32).reshape(())


def _passes(name: str, value) -> tuple:
    items = (value,) if isinstance(value, int | np.integer) else tuple(value)
    out = tuple(
        int(v) if isinstance(v, int | np.integer) else tuple(int(x) for x in v) for v in items
    )
    if not out:
        raise ValueError(f"PIV settings: {name} needs one entry per pass, got {value!r}")
    return out


def _switch(value):
    """None, a Python bool, or (arrays, tracers) a scalar bool array leaf."""
    if value is None or isinstance(value, bool | np.bool_):
        return None if value is None else bool(value)
    if isinstance(value, int | float):
        return bool(value)
    value = jnp.asarray(value)
    if value.shape != () or value.dtype != jnp.bool_:
        raise ValueError(
            f"PIV settings: unbias must be a bool or a scalar bool array, got {value.dtype}"
            f"{list(value.shape)}"
        )
    return value


class PIVSettings(eqx.Module):
    """Settings of :func:`~lffsi_jax.correlate.piv` (defaults: the paper's Table 2 3D passes).

    windows, overlaps: one entry per pass, each an int or an ``ndim`` tuple, px (static).
    median_eps, median_threshold: normalised median test ε (px, > 0) and threshold (> 0), traced.
    order, predictor_order, smooth, symmetric, weighting, subpixel, replace_iter, window_batch,
    exclusion: as documented in ``piv`` (static).
    unbias: as in ``piv``; a bool (static) or a bool array (traced: on and off share one
    program). ``None``: on for ``piv`` and ``piv2d``, off for ``piv3d``.
    """

    median_eps: Float[ArrayLike, ""]
    median_threshold: Float[ArrayLike, ""]
    windows: tuple = eqx.field(static=True)
    overlaps: tuple = eqx.field(static=True)
    order: int | tuple[int, ...] | None = eqx.field(static=True)
    predictor_order: int = eqx.field(static=True)
    smooth: bool = eqx.field(static=True)
    symmetric: bool = eqx.field(static=True)
    weighting: str | None = eqx.field(static=True)
    subpixel: str = eqx.field(static=True)
    replace_iter: int = eqx.field(static=True)
    window_batch: int | None = eqx.field(static=True)
    exclusion: int = eqx.field(static=True)
    unbias: bool | Bool[ArrayLike, ""] | None

    def __init__(
        self,
        *,
        windows=TABLE2_WINDOWS,
        overlaps=TABLE2_OVERLAPS,
        median_eps=0.1,
        median_threshold=2.0,
        order=None,
        predictor_order: int = 3,
        smooth: bool = True,
        symmetric: bool = True,
        weighting: str | None = None,
        subpixel: str = "gauss3",
        replace_iter: int = 4,
        window_batch: int | None = None,
        exclusion: int = 2,
        unbias: bool | Bool[ArrayLike, "*_s"] | None = None,  # validated, with a message
    ):
        self.windows, self.overlaps = _passes("windows", windows), _passes("overlaps", overlaps)
        if len(self.windows) != len(self.overlaps):
            raise ValueError(
                f"PIV settings: windows {self.windows} and overlaps {self.overlaps} must "
                "have the same length (one entry per pass)"
            )
        self.median_eps = _float("median_eps", median_eps, lambda v: v > 0, "> 0 px")
        self.median_threshold = _float("median_threshold", median_threshold, lambda v: v > 0, "> 0")
        if predictor_order not in (1, 3):
            raise ValueError(
                f"PIV settings: predictor_order must be 1 or 3, got {predictor_order!r}"
            )
        if weighting not in WEIGHTINGS:
            raise ValueError(
                f"PIV settings: weighting must be one of {WEIGHTINGS}, got {weighting!r}"
            )
        if subpixel not in SUBPIXEL:
            raise ValueError(f"PIV settings: subpixel must be one of {SUBPIXEL}, got {subpixel!r}")
        for name, n, lo in (
            ("replace_iter", replace_iter, 0),
            ("exclusion", exclusion, 0),
            ("window_batch", 1 if window_batch is None else window_batch, 1),
        ):
            if int(n) != n or n < lo:
                raise ValueError(f"PIV settings: {name} must be an integer ≥ {lo}, got {n!r}")
        self.order = (
            order if order is None or isinstance(order, int) else tuple(int(o) for o in order)
        )
        self.predictor_order, self.smooth, self.symmetric = (
            int(predictor_order),
            bool(smooth),
            bool(symmetric),
        )
        self.weighting, self.subpixel, self.replace_iter = weighting, subpixel, int(replace_iter)
        self.window_batch = None if window_batch is None else int(window_batch)
        self.exclusion = int(exclusion)
        self.unbias = _switch(unbias)


FIELDS = tuple(f.name for f in dataclasses.fields(PIVSettings))


def piv_settings(settings: PIVSettings | None = None, **overrides) -> PIVSettings:
    """``settings`` (default :class:`PIVSettings`) with the ``overrides`` replaced; ValueError
    naming unknown keywords."""
    unknown = set(overrides) - set(FIELDS)
    if unknown:
        raise ValueError(f"unknown PIV setting(s) {sorted(unknown)}; allowed: {sorted(FIELDS)}")
    base = PIVSettings() if settings is None else settings
    if not isinstance(base, PIVSettings):
        raise ValueError(f"settings must be a PIVSettings, got {type(base).__name__}")
    if not overrides:
        return base
    return PIVSettings(**({k: getattr(base, k) for k in FIELDS} | overrides))
