"""The suite runs with every annotation of the package checked (pyproject's addopts)."""

import jax.numpy as jnp
import jaxtyping
import pytest

from lffsi_jax.correlate import piv2d
from lffsi_jax.fsi import dominant_frequency


def test_annotations_are_checked_at_test_time():
    # a (4, 2) trace breaks ``Float[ArrayLike, " T"]``: the checker stops it before the body's
    # own shape message, which it would reach without the import hook
    with pytest.raises(jaxtyping.TypeCheckError, match="trace"):
        dominant_frequency(jnp.zeros((4, 2)), 0.1)
    # dtype too: integer images are not ``Float``
    with pytest.raises(jaxtyping.TypeCheckError, match="img_a"):
        piv2d(jnp.zeros((64, 64), jnp.int32), jnp.zeros((64, 64)))


def test_traced_floats_pass_the_checks():
    # float hyperparameters are traced (``FloatLike``), and a 0-d array is a valid value
    t = jnp.arange(64) * 0.01
    f = dominant_frequency(jnp.cos(2 * jnp.pi * 12.5 * t), jnp.asarray(0.01))
    assert abs(float(f) - 12.5) < 0.2
