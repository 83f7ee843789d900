"""PIV-guided bins (``bin_tracks(guide=…)``, ``_bin_guide.py``): a guide off by a constant or an
affine field gives the bins of the exact field (the tracks set the value); a curved field's
single-point bins lose their gradient × offset error against an exact guide where the tracks
alone keep it; the unguided component is untouched; NaN vectors, bad shapes and names; the
driver, the settings, the CLI flag and ``tracks.nc``."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax.track import Tracks, TrackSettings, bin_tracks
from lffsi_jax.track._bin_guide import guide_at, guide_field
from lffsi_jax.track._median_test import median_outliers

GRID = (np.linspace(-2.4, 2.4, 5), np.linspace(-2.4, 2.4, 5), np.linspace(-1.2, 1.2, 3))
SHAPE = (3, 5, 5)  # nz, ny, nx


def _pairs(mid, vel) -> Tracks:
    """Two-frame tracks whose pair point is ``mid (n, 3)`` mm with velocity ``vel (n, 3)``."""
    return Tracks(np.stack([mid - 0.5 * vel, mid + 0.5 * vel], 1), np.full(2, len(mid)))


def _centres() -> np.ndarray:
    z, y, x = np.meshgrid(GRID[2], GRID[1], GRID[0], indexing="ij")
    return np.stack([x, y, z], -1)  # (nz, ny, nx, 3)


def _ring(p: np.ndarray) -> np.ndarray:
    """A curved field (n, 3) mm/frame: a roll about z with a 6 mm core."""
    x, y = p[..., 0], p[..., 1]
    s = 0.3 * np.exp(-(x**2 + y**2) / 36.0)
    return np.stack([-y * s, x * s, 0.05 * np.sin(x)], -1)


def _one_per_bin(rng) -> np.ndarray:
    """A point in every bin, up to 0.4 of a cell off its centre (the sparse-tracks case)."""
    c = _centres().reshape(-1, 3)
    return c + rng.uniform(-0.4, 0.4, c.shape) * np.array([1.2, 1.2, 1.2])


def test_an_ideal_guide_removes_the_single_point_offset_error(rng):
    mid = _one_per_bin(rng)
    tr = _pairs(mid, _ring(mid))
    truth = _ring(_centres())
    guide = truth[None]  # an ideal PIV: the field at its vectors
    alone = bin_tracks(tr, GRID, statistic="mean")
    guided = bin_tracks(tr, GRID, statistic="mean", guide=guide)
    assert guided.guided == "uv" and alone.guided == "none"
    np.testing.assert_array_equal(guided.count, alone.count)
    e_alone = np.abs(alone.velocity[0, ..., :2] - truth[..., :2])
    e_guided = np.abs(guided.velocity[0, ..., :2] - truth[..., :2])
    # measured (seeds 0-2): rms 0.063-0.066 mm/frame alone, 0.009-0.011 guided (what is left
    # is the trilinear guide's own error over 1.2 mm cells); max 0.135-0.143 and 0.032-0.036
    assert e_alone.max() > 0.1
    assert e_guided.max() < 0.35 * e_alone.max()
    assert np.sqrt((e_guided**2).mean()) < 0.25 * np.sqrt((e_alone**2).mean())
    np.testing.assert_array_equal(guided.velocity[..., 2], alone.velocity[..., 2])  # w alone


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    bias=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
    slope=st.lists(st.floats(-0.2, 0.2), min_size=9, max_size=9),
    statistic=st.sampled_from(["mean", "median", "linear"]),
)
def test_a_guide_off_by_an_affine_field_gives_the_same_bins(seed, bias, slope, statistic):
    """The guide only carries each point to its centre: adding an affine field ``L`` to it
    changes a bin by ``L(c) − bin(L(p))``, which is 0 for a constant (every statistic) and for
    any affine ``L`` where the linear fit is fitted (support > 0)."""
    r = np.random.default_rng(seed)
    mid = r.uniform([-3, -3, -1.8], [3, 3, 1.8], (800, 3))
    vel = _ring(mid) + r.normal(0, 0.01, mid.shape)
    tr = _pairs(mid, vel)
    guide = _ring(_centres())[None] + r.normal(0, 0.02, (1, *SHAPE, 3))  # a noisy PIV
    b, g = np.asarray(bias), np.asarray(slope).reshape(3, 3)
    base = bin_tracks(tr, GRID, statistic=statistic, guide=guide, guided="uvw")
    occ = base.count > 0
    moved = bin_tracks(tr, GRID, statistic=statistic, guide=guide + b, guided="uvw")
    np.testing.assert_allclose(moved.velocity[occ], base.velocity[occ], atol=1e-9)
    if statistic == "linear":
        tilted = guide + _centres() @ g.T
        moved = bin_tracks(tr, GRID, statistic=statistic, guide=tilted, guided="uvw")
        fitted = occ & (base.support > 0)
        assert fitted.sum() > 0.8 * occ.sum()
        np.testing.assert_allclose(moved.velocity[fitted], base.velocity[fitted], atol=1e-9)


def test_none_equals_no_guide_and_the_median_test_sees_the_tracks(rng):
    mid = rng.uniform([-3, -3, -1.8], [3, 3, 1.8], (300, 3))
    vel = _ring(mid)
    vel[:5] += 0.5  # five wrong tracks: the test on their own velocities drops them
    tr = _pairs(mid, vel)
    guide = _ring(_centres())[None]  # residuals of the wrong five: 0.5, of the rest: ≈ 0
    plain = bin_tracks(tr, GRID, median_test=2.0)
    none = bin_tracks(tr, GRID, median_test=2.0, guide=guide, guided="none")
    np.testing.assert_array_equal(none.velocity, plain.velocity)
    guided = bin_tracks(tr, GRID, median_test=2.0, guide=guide)
    np.testing.assert_array_equal(guided.count, plain.count)  # the same points binned
    pos, v = tr.pair_points()
    assert median_outliers(pos, v, 2.0)[:5].all()  # … without the five wrong ones
    occ = plain.count > 0
    assert not np.allclose(guided.velocity[occ][:, :2], plain.velocity[occ][:, :2])


def test_guide_validation_and_nan_vectors():
    g = np.zeros((2, *SHAPE, 3))
    with pytest.raises(ValueError, match=r"bin guide has shape .* the bins"):
        guide_field(g, 1, SHAPE)
    with pytest.raises(ValueError, match="bin guide must be one of"):
        bin_tracks(_pairs(np.zeros((1, 3)), np.ones((1, 3))), GRID, guide=g[:1], guided="w")
    g[0, 1, 2, 3, 0] = np.nan  # one missing vector: filled by its nearest neighbour
    g[0, ..., 0] += np.arange(5)  # x-dependent so the fill is visible
    f = guide_field(g[:1], 1, SHAPE)
    assert np.isfinite(f).all() and f[0, 1, 2, 3, 0] in (2.0, 4.0)
    g[0, ..., 1] = np.nan
    with pytest.raises(ValueError, match="without one finite vector"):
        guide_field(g[:1], 1, SHAPE)


def test_guide_is_trilinear_and_extrapolates_linearly():
    rng = np.random.default_rng(3)
    a = rng.normal(size=3)
    g = (_centres() @ np.diag(a))[None]  # u = a0 x, v = a1 y, w = a2 z on the grid
    p = rng.uniform([-4, -4, -2.5], [4, 4, 2.5], (50, 3))  # inside and beyond the vectors
    np.testing.assert_allclose(guide_at(g, GRID, np.zeros(50, int), p), p * a, atol=1e-12)


def test_settings_driver_cli_and_file(tmp_path, capsys):
    import argparse

    from lffsi_jax.cli.main import main
    from lffsi_jax.cli.track import add_parser
    from lffsi_jax.io.tracks import read_tracks, tracks_dataset, write_tracks
    from lffsi_jax.pipeline._config import load_run_config, track_settings

    assert TrackSettings().bin_guide == "uv"
    with pytest.raises(ValueError, match="bin_guide must be one of"):
        TrackSettings(bin_guide="w")
    cfg, _, _ = load_run_config()
    assert track_settings(cfg).bin_guide == "uv"
    (tmp_path / "g.toml").write_text('[tracking]\nbin_guide = "none"\n')
    assert track_settings(load_run_config(tmp_path / "g.toml")[0]).bin_guide == "none"
    p = argparse.ArgumentParser()
    add_parser(p.add_subparsers())
    args = p.parse_args(
        ["track", "f.npy", "--camera", "c.toml", "--out", "o", "--bin-guide", "none"]
    )
    assert args.bin_guide == "none"
    cmd = ["track", "f.npy", "--camera", "c.toml", "--out", str(tmp_path / "o"), "--bin-guide"]
    assert main([*cmd, "uv"]) == 1  # nothing to guide by without the PIV field
    err = capsys.readouterr().err
    assert "add --predictor piv" in err and "Traceback" not in err
    mid = np.random.default_rng(1).uniform(-2, 2, (40, 3))
    tr = _pairs(mid, _ring(mid))
    b = bin_tracks(tr, GRID, guide=_ring(_centres())[None])
    write_tracks(tmp_path / "out", tr, b, vtk=False)
    _, back = read_tracks(tmp_path / "out" / "tracks.nc")
    assert back.guided == "uv"
    ds = tracks_dataset(tr, b)
    assert [ds[c].attrs["guided_by_piv"] for c in "uvw"] == [1, 1, 0]
    np.testing.assert_allclose(back.velocity, b.velocity, atol=1e-6, equal_nan=True)
