"""Normalised median test of the pair points (``_median_test.py``, ``bin_tracks(median_test=)``,
``[tracking] median_test``, ``lffsi track --median-test``): against a brute-force reference, on
tracks of a smooth field with injected wrong depths, and through the settings."""

from __future__ import annotations

import numpy as np
import pytest

from lffsi_jax.track import Tracks, TrackSettings, bin_tracks
from lffsi_jax.track._median_test import median_outliers

F = 5


def _reference(pos, vel, threshold, eps, k=8):
    """Brute force: every point against the median of its k nearest others (full sort)."""
    bad = np.zeros(pos.shape[:2], bool)
    for p in range(pos.shape[1]):
        ok = np.flatnonzero(np.all(np.isfinite(pos[:, p]) & np.isfinite(vel[:, p]), -1))
        for i in ok:
            d = np.linalg.norm(pos[ok, p] - pos[i, p], axis=1)
            nb = ok[np.argsort(d, kind="stable")[1 : k + 1]]
            med = np.median(vel[nb, p], 0)
            spread = np.median(np.abs(vel[nb, p] - med), 0)
            bad[i, p] = np.any(np.abs(vel[i, p] - med) / (spread + eps) > threshold)
    return bad


def _rotation(xyz):
    """A smooth field (mm/frame): rotation about z plus a gentle w(x)."""
    x, y = xyz[..., 0], xyz[..., 1]
    return np.stack([-0.05 * y, 0.05 * x, 0.02 * x], -1)


def _scene(rng, n=150, n_bad=10):
    """Straight tracks of the field (F frames) and the same with ``n_bad`` tracks given a
    depth drift (w off by 0.1 mm/frame): positions (n, F, 3), the drifted track ids."""
    p0 = rng.uniform(-2, 2, (n, 3))
    pos = p0[:, None] + np.arange(F)[None, :, None] * _rotation(p0)[:, None]
    bad = rng.choice(n, n_bad, replace=False)
    wrong = pos.copy()
    wrong[bad, :, 2] += 0.1 * np.arange(F)
    return pos, wrong, bad


def test_median_test_matches_the_brute_force_reference(rng):
    _, wrong, _ = _scene(rng, n=60)
    wrong[3, 2] = np.nan  # a gap
    tr = Tracks(wrong, np.full(F, 60))
    pos, vel = tr.pair_points()
    vel = vel + rng.normal(size=vel.shape) * 0.002
    for thr, eps in ((2.0, 0.0), (3.0, 0.004)):
        np.testing.assert_array_equal(
            median_outliers(pos, vel, thr, eps), _reference(pos, vel, thr, eps)
        )
    assert not median_outliers(pos, vel, 0.0).any()  # 0: off


def test_median_test_drops_drifting_depths_and_keeps_the_field(rng):
    good, wrong, bad = _scene(rng)
    sig = np.full(good.shape, 0.02)  # mm: ε (the median 1σ of the pair velocities) ≈ 0.01
    tr = Tracks(wrong, np.full(F, len(wrong)), sigma=sig)
    pos, vel = tr.pair_points()
    flagged = median_outliers(pos, vel, 2.0, 0.01)
    assert flagged[bad].all()  # every pair point of every drifting track
    others = np.setdiff1d(np.arange(len(wrong)), bad)
    assert flagged[others].mean() < 0.05
    grid = tuple(np.linspace(-1.5, 1.5, 4) for _ in range(3))
    bounds = [[-2, 2]] * 3

    def w_error(bins):
        centres = np.stack(np.meshgrid(grid[2], grid[1], grid[0], indexing="ij")[::-1], -1)
        err = bins.velocity - _rotation(centres)[None]
        return np.nanstd(err[..., 2]), int((bins.count > 0).sum())

    plain, n_plain = w_error(bin_tracks(tr, grid, bounds=bounds))
    tested, n_tested = w_error(bin_tracks(tr, grid, bounds=bounds, median_test=2.0))
    truth, _ = w_error(bin_tracks(Tracks(good, tr.n_detected), grid, bounds=bounds))
    assert plain > 3 * tested and tested < 2 * truth + 1e-3, (plain, tested, truth)
    assert n_tested >= 0.8 * n_plain
    with pytest.raises(ValueError, match="median_test"):
        bin_tracks(tr, grid, median_test=-1.0)


def test_median_test_and_robust_depth_settings(tmp_path):
    import argparse

    from lffsi_jax.cli import track as cli
    from lffsi_jax.pipeline._config import load_run_config, track_settings

    d = TrackSettings()
    assert d.robust_depth is False and d.median_test == 2.0  # the measured defaults
    cfg, _, _ = load_run_config()
    s = track_settings(cfg)
    assert (s.robust_depth, s.median_test) == (d.robust_depth, d.median_test)
    (tmp_path / "on.toml").write_text("[tracking]\nrobust_depth = true\nmedian_test = 0.0\n")
    cfg, _, _ = load_run_config(tmp_path / "on.toml")
    s = track_settings(cfg)
    assert s.robust_depth is True and s.median_test == 0.0
    with pytest.raises(ValueError, match="median_test"):
        TrackSettings(median_test=-2.0)
    parser = argparse.ArgumentParser()
    cli.add_parser(parser.add_subparsers())
    base = ["track", "v.npy", "--camera", "c.toml", "--out", "o"]
    s = cli._link_settings(parser.parse_args(base))
    assert s.robust_depth is False and s.median_test == 2.0
    s = cli._link_settings(parser.parse_args([*base, "--robust-depth", "--median-test", "3"]))
    assert s.robust_depth is True and s.median_test == 3.0
    with pytest.raises(ValueError, match="--median-test"):
        cli._link_settings(parser.parse_args([*base, "--median-test", "-1"]))
