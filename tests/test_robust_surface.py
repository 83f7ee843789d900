"""Surface-stage robustness on sparse point clouds (issue 13, the robustness matrix's rect
surface column): the plane outlier test on the few windows of a small crop."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from lffsi_jax.structure._outliers import plane_outlier_test

ML = 0.154  # mm per microlens of the Table-1 camera in object space at −8 mm
# The 0° plate at −8 mm of the "missing + dim lenslets" condition (benchmarks/robustness.py,
# 56×42-lenslet crop: a 4×6 grid of 16-px windows, 13 of 24 valid): window index, (x, y) mm
# and the measured depth error in microlenses (std 0.16; two points at ±0.25 ml).
IDX = [0, 1, 4, 5, 6, 10, 15, 16, 17, 19, 21, 22, 23]
X = [2.98, 1.84, -1.87, -3.16, 3.01, -1.88, -0.97, -1.82, -3.16, 1.71, -0.99, -1.68, -3.27]
Y = [1.96, 1.95, 1.98, 2.0, 1.1, 0.09, -0.76, -0.46, -0.69, -1.91, -1.4, -1.5, -1.52]
ERR = [0.08, -0.25, -0.01, 0.13, 0.42, 0.1, 0.09, 0.03, -0.27, 0.05, -0.05, 0.04, 0.1]


def _cloud(slope=(0.0, 0.0)):
    xyz = np.full((24, 3), np.nan, np.float32)
    x, y = np.asarray(X), np.asarray(Y)
    xyz[IDX] = np.stack([x, y, -8.0 + slope[0] * x + slope[1] * y + np.asarray(ERR) * ML], -1)
    valid = np.zeros(24, bool)
    valid[IDX] = True
    return xyz, valid


def _test(xyz, valid):
    out, res = plane_outlier_test(jnp.asarray(xyz), jnp.asarray(valid), (4, 6), eps=0.02)
    return np.asarray(out), np.asarray(res)


def test_sparse_plate_keeps_its_corner_points():
    """None of the 13 points is 2× the noise level (0.02 mm = 0.13 ml) off its neighbours'
    plane by more than that plane's own uncertainty at the point: none is flagged. Before the
    leverage term, windows 4, 17 and 23 (corners of the grid, extrapolated from one side) were
    flagged, leaving 10 points (the benchmark's "only 8 valid points" stop with other draws)."""
    xyz, valid = _cloud((0.3, -0.2))  # an inclined plane: the test is invariant to it
    out, res = _test(xyz, valid)
    assert not out.any(), np.where(out)[0]
    assert np.isfinite(res[[4, 17, 23]]).all()  # tested, not skipped


def test_sparse_plate_still_flags_a_real_outlier():
    """A point 1 mm off the plate (6.5 ml, ~40× the noise) is flagged, and only it."""
    xyz, valid = _cloud((0.3, -0.2))
    xyz[16, 2] += 1.0
    out, _ = _test(xyz, valid)
    assert set(np.where(out)[0]) == {16}


def _dark(tmp_path, noise_seed):
    from lffsi_jax.io.tiff import read_tiff
    from lffsi_jax.synth import SynthConfig, write_dataset

    cfg = {
        "camera": {"preset": "imperx_b6620", "lattice": "rectangular", "crop": [4, 4]},
        "sequence": {"n_frames": 1, "seed": 3, "noise_seed": noise_seed},
        "particles": None,
        "flow": {"kind": "none"},
        "surface": {"kind": "none"},
        "target": {"enabled": False},
        "output": {"components": False},
        "sensor": {"read_noise_counts": 2.0, "dsnu_counts": 6.0, "white_samples_per_pixel": 1},
    }
    out = tmp_path / f"noise_{noise_seed}"
    write_dataset(SynthConfig.model_validate(cfg), out, progress=False)
    return read_tiff(out / "dark.tif").astype(np.float64)


def test_noise_seed_redraws_the_noise_not_the_fixed_pattern(tmp_path):
    """Two dark frames of one data set with noise seeds None and 1: their difference holds the
    read noise only (variance 2·(2² + 1/12) counts², rounding included), the fixed pattern of
    σ 6 counts (``dsnu_counts``, drawn from ``seed``) cancels; the same noise seed twice gives
    the same frame."""
    a, b = _dark(tmp_path, None), _dark(tmp_path, 1)
    var = np.var(a - b) / 2
    expect = 2.0**2 + 1 / 12
    assert abs(var / expect - 1) < 5 * np.sqrt(2 / a.size), var  # variance sampling error, 5σ
    assert np.var(a) > 5 * expect  # the pattern is there (6² ≫ 2²)
    np.testing.assert_array_equal(_dark(tmp_path, 1), b)
