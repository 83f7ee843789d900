"""Robust Eulerian bins (``bin_tracks(weights=, statistic=, max_chi2=)``): the velocity variance
propagated through the track fit against a pseudo-inverse, the inverse-variance mean and the
median of a bin against hand-computed values with an injected outlier track, the track-quality
gate against a swap, and the precision gate of the linking."""

from __future__ import annotations

import numpy as np
import pytest

from lffsi_jax.track import Tracks, TrackSettings, bin_tracks, link_tracks
from lffsi_jax.track._consistency import quality
from lffsi_jax.track._link import precise

F = 6
GRID = (np.array([0.0]), np.array([0.0]), np.array([0.0]))  # one bin: the cell ±0.5 mm


def _line(p0, v, n_frames=F):
    return np.asarray(p0, float)[None] + np.arange(n_frames)[:, None] * np.asarray(v, float)


def _velocity_map(frames_present, centre, half_window=2, order=2):
    """Independent reference: the row of ``pinv(A)`` that gives the velocity at ``centre`` from
    the samples of the window (|frame − centre| ≤ half_window), degree lowered to the samples."""
    f = np.array([k for k in frames_present if abs(k - centre) <= half_window], float)
    deg = min(order, len(f) - 1)
    a = (f - centre)[:, None] ** np.arange(deg + 1)
    return f.astype(int), np.linalg.pinv(a)[1]


def test_velocity_variance_matches_the_pseudo_inverse(rng):
    pos = _line([0.1, -0.1, 0.0], [0.02, 0.01, -0.03])[None].repeat(2, 0)
    pos[1, 3] = np.nan  # a gap: the windows around it lose a sample
    sig = rng.uniform(0.005, 0.05, pos.shape)
    tr = Tracks(pos, np.full(F, 2), sigma=np.where(np.isfinite(pos), sig, np.nan))
    var = tr.pair_variance()
    for n in range(2):
        present = [k for k in range(F) if np.isfinite(pos[n, k, 0])]
        for p in range(F - 1):
            if p not in present or p + 1 not in present:
                assert np.all(np.isnan(var[n, p]))
                continue
            f, row = _velocity_map(present, p + 0.5)
            want = (row[:, None] ** 2 * sig[n, f] ** 2).sum(0)
            np.testing.assert_allclose(var[n, p], want, rtol=1e-10)
    # not a trivial answer: the variances differ from frame to frame and from a plain σ²
    assert np.ptp(var[0, :, 2]) > 0 and not np.allclose(var[0], sig[0, :-1] ** 2)


def _bin_scene():
    """Five constant-velocity tracks through the one bin at the pair (2, 3): four good ones of
    w = 0.10 … 0.13 mm/frame with small, different 1σ, one outlier (w = 0.5) with a large 1σ."""
    w = np.array([0.10, 0.11, 0.12, 0.13, 0.50])
    s = np.array([0.010, 0.020, 0.015, 0.010, 0.200])
    pos = np.stack(
        [_line([0.05 * k - 0.1, 0.0, -2.5 * wk], [0.0, 0.0, wk]) for k, wk in enumerate(w)]
    )
    sig = np.broadcast_to(s[:, None, None], pos.shape).copy()
    return Tracks(pos, np.full(F, 5), sigma=sig), w, s


def test_weighted_mean_and_median_by_hand():
    tracks, w, s = _bin_scene()
    p = 2  # the pair (2, 3): every track's mid-point lies inside the bin then
    plain = bin_tracks(tracks, GRID)
    ivar = bin_tracks(tracks, GRID, weights="inverse_variance")
    med = bin_tracks(tracks, GRID, statistic="median")
    assert plain.count[p, 0, 0, 0] == 5
    # hand: the track fit of a straight line is exact, so each point's w is its track's; its
    # variance is σ² Σ L² with the same window map L for every track (same frames present)
    _, row = _velocity_map(range(F), p + 0.5)
    var = s**2 * np.sum(row**2)
    want_mean = np.mean(w)
    want_ivar = np.sum(w / var) / np.sum(1 / var)
    want_sigma = 1 / np.sqrt(np.sum(1 / var))
    np.testing.assert_allclose(plain.velocity[p, 0, 0, 0, 2], want_mean, rtol=1e-9)
    np.testing.assert_allclose(ivar.velocity[p, 0, 0, 0, 2], want_ivar, rtol=1e-9)
    np.testing.assert_allclose(ivar.sigma[p, 0, 0, 0, 2], want_sigma, rtol=1e-9)
    np.testing.assert_allclose(med.velocity[p, 0, 0, 0, 2], 0.12, rtol=1e-9)
    # the outlier pulls the plain mean (0.192) far from the good tracks; the robust ones stay
    good = w[:4].mean()
    assert abs(plain.velocity[p, 0, 0, 0, 2] - good) > 0.05
    assert abs(ivar.velocity[p, 0, 0, 0, 2] - good) < 0.01
    assert abs(med.velocity[p, 0, 0, 0, 2] - good) < 0.01


def test_even_median_and_weighted_median():
    tracks, _, _ = _bin_scene()
    four = tracks.subset(np.arange(4))
    np.testing.assert_allclose(
        bin_tracks(four, GRID, statistic="median").velocity[2, 0, 0, 0, 2], 0.115, rtol=1e-9
    )
    # weights 1/σ²·const: 1/1e-4, 1/4e-4, 1/2.25e-4, 1/1e-4, 1/0.04 → sorted by w the cumulative
    # weight reaches half the total (≈ 2.9e4 of 2.9e4·2) at w = 0.12
    wm = bin_tracks(tracks, GRID, statistic="median", weights="inverse_variance")
    np.testing.assert_allclose(wm.velocity[2, 0, 0, 0, 2], 0.12, rtol=1e-9)


def test_quality_gate_drops_a_swapped_track(rng):
    n, sd = 40, 0.01
    v = rng.normal(0, 0.05, (n, 3))
    pos = np.stack([_line(rng.uniform(-0.3, 0.3, 3), v[k]) for k in range(n)])
    pos += rng.normal(0, sd, pos.shape)
    pos[0, 3:] += [0.0, 0.0, 0.2]  # a swap onto a neighbour 0.2 mm (20 σ) deeper
    tracks = Tracks(pos, np.full(F, n), sigma=np.full(pos.shape, sd))
    q = quality(tracks)
    # measured: the swapped track 18× the median track; under pure noise (9 degrees of freedom
    # per track) the 99.9 % point of χ²₉/9 over its median is 3.3
    assert q[0] > 12 and np.max(q[1:]) < 6, (q[0], np.max(q[1:]))
    counts = bin_tracks(tracks, GRID).count.sum()
    gated = bin_tracks(tracks, GRID, max_chi2=8.0)
    assert gated.count.sum() == counts - (F - 1)  # exactly the swapped track's five points
    with pytest.raises(ValueError, match="sigma"):
        bin_tracks(Tracks(pos, np.full(F, n)), GRID, max_chi2=10.0)


def test_precision_gate_and_bad_options():
    sig = np.array([[0.01, 0.01, 0.05], [0.012, 0.009, 0.3], [0.011, 0.05, 0.06], [0.01] * 3])
    np.testing.assert_array_equal(precise(sig, 3.0), [True, False, False, True])
    assert precise(sig, 0.0).all() and precise(np.full((3, 3), np.nan), 2.0).all()
    frames = [np.array([[0.0, 0, 0], [1.0, 1, 1], [2.0, 2, 2]]) + 0.01 * t for t in range(F)]
    sigmas = [np.array([[0.01, 0.01, 0.01], [0.01, 0.01, 0.5], [0.01, 0.01, 0.012]])] * F
    tr = link_tracks(frames, TrackSettings(max_sigma_ratio=2.0), sigmas=sigmas)
    assert tr.n_tracks == 2 and np.allclose(tr.position[:, 0, 0], [0.0, 2.0])
    assert link_tracks(frames, TrackSettings(), sigmas=sigmas).n_tracks == 3
    tracks, _, _ = _bin_scene()
    with pytest.raises(ValueError, match="weights"):
        bin_tracks(tracks, GRID, weights="counts")
    with pytest.raises(ValueError, match="statistic"):
        bin_tracks(tracks, GRID, statistic="mode")
    with pytest.raises(ValueError, match="sigma"):
        bin_tracks(Tracks(tracks.position, tracks.n_detected), GRID, weights="inverse_variance")


def test_run_config_keys_reach_the_linking_and_bins(tmp_path):
    from lffsi_jax.pipeline._config import load_run_config, track_settings

    cfg, _, _ = load_run_config()
    s, d = track_settings(cfg), TrackSettings()
    assert cfg.tracking.shake is True  # the Shake-The-Box frame: the driver's default
    from lffsi_jax.pipeline._config import locate_settings
    from lffsi_jax.track import tracking_settings

    lib = tracking_settings(None, raw=True, n_views=9, volume_mm=(-1, 1, -1, 1, -1, 1))
    assert float(locate_settings(cfg).max_intensity_ratio) == 1.5  # the merged-particle cull
    assert float(lib.locate.max_intensity_ratio) == 1.5 and lib.shake
    assert locate_settings(cfg).split == lib.locate.split is False  # merged fits: dropped
    for k in ("max_sigma_ratio", "bin_weights", "bin_statistic", "max_chi2"):
        assert getattr(s, k) == getattr(d, k), k  # run and library defaults agree
    text = "[tracking]\nshake = false\nmax_sigma_ratio = 2.5\nbin_weights = 'inverse_variance'\n"
    text += "bin_statistic = 'median'\nmax_chi2 = 6.0\nsplit = true\n"
    (tmp_path / "on.toml").write_text(text)
    cfg, _, _ = load_run_config(tmp_path / "on.toml")
    s = track_settings(cfg)
    assert cfg.tracking.shake is False and s.max_sigma_ratio == 2.5 and s.max_chi2 == 6.0
    assert locate_settings(cfg).split
    assert s.bin_weights == "inverse_variance" and s.bin_statistic == "median"
    (tmp_path / "bad.toml").write_text("[tracking]\nbin_statistic = 'mode'\n")
    with pytest.raises(ValueError, match="bin_statistic"):
        load_run_config(tmp_path / "bad.toml")


def test_sigma_round_trips_through_tracks_nc(tmp_path):
    from lffsi_jax.io.tracks import read_tracks, write_tracks

    tracks, _, _ = _bin_scene()
    bins = bin_tracks(tracks, GRID, weights="inverse_variance")
    write_tracks(tmp_path, tracks, bins, vtk=False)
    back, bback = read_tracks(tmp_path / "tracks.nc")
    np.testing.assert_allclose(back.sigma, tracks.sigma, rtol=1e-6)  # float32 on disk
    np.testing.assert_allclose(bback.sigma, bins.sigma, rtol=1e-6, equal_nan=True)
    np.testing.assert_allclose(bback.velocity, bins.velocity, rtol=1e-6, equal_nan=True)
