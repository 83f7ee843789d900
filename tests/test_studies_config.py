"""``StudyConfig.small``: the reduced ring case the benchmarks share."""

import numpy as np

from lffsi_jax.studies import StudyConfig


def test_small_case_is_the_benchmarks_reduced_ring_and_takes_overrides():
    cfg = StudyConfig.small(n_frames=7, pairs=(0, 1))
    lat = cfg.camera().lattice
    assert (lat.n_s, lat.n_t) == (80, 80)
    uv = cfg.uv()
    assert uv.shape == (25, 2) and np.allclose(np.abs(uv).max(axis=0), 4.0)
    assert cfg.volume == (-5.0, 5.0, -5.0, 5.0, -3.0, 3.0) and cfg.ring_radius == 2.5
    assert (cfg.n_frames, cfg.pairs) == (7, (0, 1))
    assert StudyConfig().n_frames == 400  # the defaults are untouched
