"""Shared test harness: strict numerics, a seeded PRNG key, hypothesis profile."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, settings

jax.config.update("jax_numpy_rank_promotion", "raise")

settings.register_profile(
    "lffsi",
    deadline=None,
    max_examples=20,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
    print_blob=True,
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "lffsi"))

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture
def seed(request) -> int:
    """Seed for this test (``LFFSI_TEST_SEED`` overrides); printed when the test fails."""
    value = int(os.environ.get("LFFSI_TEST_SEED", "0"))
    request.node.user_properties.append(("seed", value))
    return value


@pytest.fixture
def key(seed):
    return jax.random.key(seed)


@pytest.fixture
def rng(seed) -> np.random.Generator:
    return np.random.default_rng(seed)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    if rep.failed:
        seeds = [v for k, v in item.user_properties if k == "seed"]
        if seeds:
            rep.sections.append(("seed", f"test seed = {seeds[0]} (set LFFSI_TEST_SEED to rerun)"))


@pytest.fixture
def shared_data() -> Path:
    """``../shared/data``; the test is skipped when it is absent."""
    path = SHARED / "data"
    if not path.is_dir():
        pytest.skip("../shared/data is absent")
    return path
