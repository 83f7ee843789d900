"""Shared test harness: strict numerics, a seeded PRNG key, hypothesis profile."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, settings


def _faster_xla_compiles() -> None:
    """XLA's CPU backend at optimisation level 1 (default 3) in this process and those the tests
    start (``XLA_FLAGS``, read when JAX first makes a backend, after this import; a level given
    in ``XLA_FLAGS`` is kept). The suite's time is mostly compilation; side by side (load 10-20),
    the README tour's surface frame compiled in 40.6 s of CPU instead of 45.2 s and ran as fast
    (1.4 s), its flow pair took 23.7 s instead of 29.5 s on its first call and 2.9 s instead of
    5.9 s on its second, ``test_flow_mart.py`` 42.1 s instead of 45.1 s."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_optimization_level=1".strip()


_faster_xla_compiles()

jax.config.update("jax_numpy_rank_promotion", "raise")


def _single_threaded_blas() -> None:
    """One BLAS/LAPACK thread per process (this one, its xdist workers and subprocesses, through
    the environment): the suite runs a process per core, and two OpenBLAS threads per process
    on a loaded 2-core machine made a 2048 × 126 SVD take 2–7 s instead of 0.15 s (measured)."""
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")
    from threadpoolctl import threadpool_limits  # numpy (and its BLAS) is loaded already

    threadpool_limits(int(os.environ["OPENBLAS_NUM_THREADS"]))


_single_threaded_blas()


def _compilation_cache() -> str | None:
    """One on-disk JAX compilation cache per test run, shared by the xdist workers and the
    processes the tests start (Dask workers, ``benchmarks/gpu.py --tiny``, notebook kernels),
    which inherit it through ``JAX_COMPILATION_CACHE_DIR``: a program that one process compiled
    is loaded by the others, not compiled again. Every program is kept, not only those over 1 s
    (JAX's default, ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS``, inherited too): the Dask
    workers of ``test_pipeline_run.py`` otherwise compile again the hundreds of small programs
    the synchronous run compiled (measured, one process: the Dask test 75.1 → 49.6 s of CPU; the
    synchronous run, which writes them, 100.6 → 100.0 s). Returns the folder this process
    created (removed at the end of the run), None when it was inherited or given (set
    ``JAX_COMPILATION_CACHE_DIR`` to keep a cache across runs)."""
    created = None
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        created = tempfile.mkdtemp(prefix="lffsi-test-jax-cache-")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = created
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
    )
    return created


_CREATED_CACHE = _compilation_cache()


def pytest_sessionfinish(session, exitstatus):
    if _CREATED_CACHE is not None:
        shutil.rmtree(_CREATED_CACHE, ignore_errors=True)


# Seconds per module on one idle core, estimated from the 20 slowest tests of the `.ci/run` of
# 2026-12-24 03:40 UTC and the per-module table of benchmarks/RESULTS.md ("Test-suite speed,
# part 2"); modules under ≈ 20 s left out. The units are sent longest first
# (``--no-loadscope-reorder`` keeps this order: by default xdist ≥ 3.5 sends the modules with the
# most tests first, which put the one-test GPU dry run and the two-test one-road module last).
_SECONDS = {
    "test_pipeline_run.py": 160,
    "test_structure_bundle.py": 95,
    "test_from_python.py": 85,
    "test_surface_one_road.py": 75,
    "test_flow_raw.py": 60,
    "test_calib_robust.py": 55,
    "test_flow_mart_kernel.py": 45,
    "test_calib_centres.py": 45,
    "test_track_split.py": 45,
    "test_flow_rectify.py": 40,
    "test_structure_hex_predictor.py": 45,
    "test_structure_rect_predictor.py": 40,
    "test_surface_speed_frame.py": 40,
    "test_flow_mart_batched.py": 40,
    "test_lightfield_grid_discs.py": 35,
    "test_structure_batch_size.py": 40,
    "test_track_cover.py": 60,
    "test_track_covariance.py": 30,
    "test_structure_hex_sweep.py": 40,
    "test_structure_hex_coverage.py": 30,
    "test_track_joint.py": 35,
    "test_correlate_chunks.py": 30,
    "test_flow_traces.py": 40,
    "test_gpu_dry_run.py": 35,
    "test_flow_hex.py": 33,
    "test_structure_traces.py": 30,
    "test_correlate_unbias.py": 20,
    "test_calib_order.py": 20,
    "test_structure_hex_windows.py": 30,
    "test_flow_mart.py": 29,
    "test_track_fit.py": 25,
    "test_structure_kernels.py": 25,
    "test_track_area.py": 22,
    "test_optics_render.py": 22,
    "test_lightfield_grid.py": 20,
    "test_synth.py": 20,
    "test_robust_causes.py": 15,
    "test_track_consistency.py": 10,
}


def pytest_collection_modifyitems(config, items):
    """Each module is one xdist work unit (``--dist loadgroup``): its module-scoped fixtures and
    compilations are made on one worker, not on both; the units go longest first (``_SECONDS``;
    the others after them in collection order), so that no worker starts a long one last."""
    for item in items:
        if next(item.iter_markers("xdist_group"), None) is None:
            item.add_marker(pytest.mark.xdist_group(item.path.stem))
    items.sort(key=lambda item: -_SECONDS.get(item.path.name, 0))  # stable: modules stay whole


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
