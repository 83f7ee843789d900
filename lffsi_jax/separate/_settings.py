"""``SeparateSettings``: every choice of a surface/particle separation, validated when built."""

from __future__ import annotations

import typing

import equinox as eqx

from lffsi_jax.separate._methods import METHODS
from lffsi_jax.separate._select import RULES

ALGORITHMS = ("robust", "pod")
OUT_DTYPES = ("same", "float32")


def _int(name: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise ValueError(f"SeparateSettings.{name}: expected an integer ≥ {lo}, got {value!r}")
    return value


def _choice(name: str, value, options) -> str:
    if value not in options:
        raise ValueError(f"SeparateSettings.{name}: expected one of {options}, got {value!r}")
    return value


# every field is validated by __check_init__ with a message naming it (config files and notebooks
# pass anything), so the test-time annotation checker stays out of the way
@typing.no_type_check
class SeparateSettings(eqx.Module):
    """How :func:`separate_stack` splits frames into surface and particle stacks.

    ``algorithm``: ``"robust"`` (default; particle-free surface modes, restored particle mean,
    per-pixel soft threshold, see ``separate._robust``) or ``"pod"`` (plain POD: surface = first
    ``modes`` modes, particles = the rest clipped at 0). ``modes``: an int ``K`` or ``"auto"``
    (chosen by ``rule`` on the input's spectrum). ``method``: the decomposition, ``"auto"``
    (fewer FLOPs), ``"snapshots"`` or ``"rsvd"`` (``seed``, ``oversample``, ``power_iters``).
    ``iterations``: robust re-estimations of the modes (one streamed POD pass each).
    ``threshold``: particle soft threshold, units of the per-pixel noise σ (0: none).
    ``block_size``: pixels per block (None: ~32 MB blocks). ``out_dtype``: ``"same"`` (the input's
    dtype, integers rounded and clipped) or ``"float32"``. ``renormalise``: scale the particle
    stack so its maximum equals the input's (one more pass).
    """

    modes: int | str = eqx.field(static=True, default="auto")
    rule: str = eqx.field(static=True, default="knee")
    algorithm: str = eqx.field(static=True, default="robust")
    method: str = eqx.field(static=True, default="auto")
    iterations: int = eqx.field(static=True, default=3)
    threshold: float = 1.0
    power_iters: int = eqx.field(static=True, default=1)
    oversample: int = eqx.field(static=True, default=5)
    seed: int = eqx.field(static=True, default=0)
    block_size: int | None = eqx.field(static=True, default=None)
    out_dtype: str = eqx.field(static=True, default="same")
    renormalise: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.modes != "auto" and (
            isinstance(self.modes, bool) or not isinstance(self.modes, int) or self.modes < 1
        ):
            raise ValueError(
                f"SeparateSettings.modes: expected 'auto' or an integer ≥ 1, got {self.modes!r}"
            )
        _choice("rule", self.rule, RULES)
        _choice("algorithm", self.algorithm, ALGORITHMS)
        _choice("method", self.method, METHODS)
        _choice("out_dtype", self.out_dtype, OUT_DTYPES)
        _int("iterations", self.iterations, 0)
        _int("power_iters", self.power_iters, 0)
        _int("oversample", self.oversample, 0)
        _int("seed", self.seed, 0)
        if self.block_size is not None:
            _int("block_size", self.block_size, 1)
        if not isinstance(self.renormalise, bool):
            raise ValueError(
                f"SeparateSettings.renormalise: expected True or False, got {self.renormalise!r}"
            )
        try:
            ok = float(self.threshold) >= 0.0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(
                f"SeparateSettings.threshold: expected a number ≥ 0 (units of the per-pixel "
                f"noise σ; 0 disables the soft threshold), got {self.threshold!r}"
            )
