"""Annotation aliases shared across the package.

The test suite checks every annotation at run time (jaxtyping's import hook with beartype, see
``pyproject.toml``), so they must admit what the functions really accept.
"""

from __future__ import annotations

import jax
import numpy as np
from jaxtyping import ArrayLike, Float

#: A real number: a Python ``float`` (or ``int``), or a 0-d floating array, traced under
#: ``jax.jit`` included (float hyperparameters are traced so that a new value does not recompile).
FloatLike = float | Float[ArrayLike, ""]

#: A NumPy or a JAX array (functions that call ``np.asarray`` on it accept both).
NumArray = np.ndarray | jax.Array
