"""MART settings as one frozen pytree: shape-setting values static, float values traced.

``iterations``, ``views_per_block``, ``exact_error`` and the blur kernel's tap radius fix the
computation's structure (static fields); the relaxation μ, the ratio regulariser ε and the
view blur σ are float32 array leaves, so a new value reuses the compiled MART. The view blur
always runs, with the taps beyond SciPy's truncation radius ``int(4σ + 0.5)`` weighted 0 (σ = 0:
a unit impulse, the views unchanged), so every σ < 1.125 lenslet shares one compilation.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

BLUR_RADIUS = 4  # static blur taps either side: enough for σ < 1.125 lenslet (int(4σ + 0.5) ≤ 4)


def _concrete(x) -> float | None:
    """``float(x)``, or None for a tracer (settings built inside a jitted function)."""
    return None if isinstance(x, jax.core.Tracer) else float(np.asarray(x))


def f32(x) -> Float[ArrayLike, ""]:
    return jnp.asarray(x, jnp.float32).reshape(())


def check(name: str, value, ok, need: str, owner: str) -> None:
    """Raise ValueError naming ``owner.name`` unless ``ok(value)`` (skipped for tracers)."""
    v = _concrete(value)
    if v is not None and not (np.isfinite(v) and ok(v)):
        raise ValueError(f"{owner}: {name} must be {need}, got {v:g}")


class MARTSettings(eqx.Module):
    """Settings of :func:`~lffsi_jax.flow.mart` (defaults: the paper's Table 2).

    relaxation: μ of the multiplicative update, in (0, 2] (paper 0.8; flag case 0.75).
    eps: regulariser of the ratio ``(I + ε)/(A E + ε)``, relative to the mean view intensity, > 0.
    view_blur: σ of a Gaussian blur of the views first, lenslets, ≥ 0 (0: none; ≈ 0.8 for
        views decoded from raw plenoptic frames).
    iterations: full sweeps over all views, ≥ 1 (static).
    views_per_block: views per multiplicative update (must divide K; static).
    exact_error: compute ‖A E − I‖/‖I‖ after every sweep (one more projection; static).
    blur_radius: taps either side of the blur kernel (static; raised to ``int(4σ + 0.5)``).
    """

    relaxation: Float[ArrayLike, ""]
    eps: Float[ArrayLike, ""]
    view_blur: Float[ArrayLike, ""]
    iterations: int = eqx.field(static=True)
    views_per_block: int = eqx.field(static=True)
    exact_error: bool = eqx.field(static=True)
    blur_radius: int = eqx.field(static=True)

    def __init__(
        self,
        *,
        relaxation=0.8,
        eps=1e-6,
        view_blur=0.0,
        iterations: int = 8,
        views_per_block: int = 1,
        exact_error: bool = False,
        blur_radius: int = BLUR_RADIUS,
    ):
        own = "MART settings"
        check("relaxation", relaxation, lambda v: 0 < v <= 2, "in (0, 2]", own)
        check("eps", eps, lambda v: v > 0, "> 0", own)
        check("view_blur", view_blur, lambda v: v >= 0, "≥ 0 lenslets", own)
        for name, n in (("iterations", iterations), ("views_per_block", views_per_block)):
            if int(n) != n or n < 1:
                raise ValueError(f"{own}: {name} must be an integer ≥ 1, got {n}")
        sigma = _concrete(view_blur)
        self.relaxation, self.eps, self.view_blur = f32(relaxation), f32(eps), f32(view_blur)
        self.iterations, self.views_per_block = int(iterations), int(views_per_block)
        self.exact_error = bool(exact_error)
        self.blur_radius = max(int(blur_radius), 0 if sigma is None else int(4.0 * sigma + 0.5))


FIELDS = tuple(f.name for f in dataclasses.fields(MARTSettings))


def mart_settings(settings: MARTSettings | None = None, **overrides) -> MARTSettings:
    """``settings`` (default :class:`MARTSettings`) with the non-None ``overrides`` replaced;
    ValueError naming unknown keywords."""
    unknown = set(overrides) - set(FIELDS)
    if unknown:
        raise ValueError(f"unknown MART setting(s) {sorted(unknown)}; allowed: {sorted(FIELDS)}")
    base = MARTSettings() if settings is None else settings
    if not isinstance(base, MARTSettings):
        raise ValueError(f"settings must be a MARTSettings, got {type(base).__name__}")
    given = {k: v for k, v in overrides.items() if v is not None}
    if not given:
        return base
    kw = {k: getattr(base, k) for k in FIELDS} | given
    if "view_blur" in given and "blur_radius" not in given:
        kw["blur_radius"] = BLUR_RADIUS  # the radius follows the new σ
    return MARTSettings(**kw)
