"""Linear Eulerian bins (``bin_tracks(statistic="linear")``, ``_bin_linear.py``): exact on a
linear field where the mean is biased, Galilean and translation invariance (hypothesis), the
fallback to the support's tricube-weighted mean (degree 0) and its 1σ, weights and the
propagated 1σ against Monte Carlo, the settings, the CLI flag and ``tracks.nc``."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax.track import Tracks, TrackSettings, bin_tracks

V0 = np.array([0.2, -0.1, 0.05])  # mm/frame
G = np.array([[0.10, -0.05, 0.02], [0.03, 0.08, -0.04], [0.05, 0.01, -0.06]])  # 1/frame
GRID = (np.linspace(-2.4, 2.4, 5), np.linspace(-2.4, 2.4, 5), np.linspace(-1.2, 1.2, 3))


def _pairs(mid, vel, sigma=None) -> Tracks:
    """Two-frame tracks whose pair point is ``mid (n, 3)`` mm with velocity ``vel (n, 3)``
    (the half-way fit of two frames is exact); ``sigma (n, 3)``: the 1σ of each position."""
    pos = np.stack([mid - 0.5 * vel, mid + 0.5 * vel], 1)
    sig = None if sigma is None else np.stack([sigma, sigma], 1)
    return Tracks(pos, np.full(2, len(mid)), sigma=sig)


def _centres(grid=GRID) -> np.ndarray:
    """(nz, ny, nx, 3) bin centres (x, y, z) mm."""
    z, y, x = np.meshgrid(grid[2], grid[1], grid[0], indexing="ij")
    return np.stack([x, y, z], -1)


def _linear_scene(rng, n=3000):
    mid = rng.uniform([-3, -3, -1.8], [3, 3, 1.8], (n, 3))
    return mid, V0 + mid @ G.T


def test_linear_field_is_exact_at_the_centres_where_the_mean_is_biased(rng):
    mid, vel = _linear_scene(rng)
    truth = V0 + _centres() @ G.T
    lin = bin_tracks(_pairs(mid, vel), GRID, statistic="linear")
    mean = bin_tracks(_pairs(mid, vel), GRID)
    occ = lin.count[0] > 0
    assert occ.all() and (lin.support[0] >= 12).all()  # every bin fitted, none fell back
    np.testing.assert_array_equal(lin.count, mean.count)  # count: the bin's own points
    e_lin = np.abs(lin.velocity[0] - truth).max()
    e_mean = np.abs(mean.velocity[0] - truth).max()
    assert e_lin < 1e-12  # a linear field: exact to rounding
    assert e_mean > 10 * e_lin and e_mean > 1e-3  # the mean: gradient × the points' offset


_SHAPES = st.sampled_from([60, 150, 400])  # sparse to dense: fallbacks and fits


@settings(max_examples=25, deadline=None)
@given(
    n=_SHAPES,
    seed=st.integers(0, 2**31 - 1),
    shift=st.lists(st.floats(-2, 2), min_size=3, max_size=3),
    move=st.lists(st.floats(-50, 50), min_size=3, max_size=3),
)
def test_galilean_shift_and_translation(n, seed, shift, move):
    r = np.random.default_rng(seed)
    mid = r.uniform([-3, -3, -1.8], [3, 3, 1.8], (n, 3))
    vel = V0 + mid @ G.T + r.normal(0, 0.02, (n, 3))
    base = bin_tracks(_pairs(mid, vel), GRID, statistic="linear")
    occ = base.count > 0
    s, t = np.asarray(shift), np.asarray(move)
    shifted = bin_tracks(_pairs(mid, vel + s), GRID, statistic="linear")
    np.testing.assert_array_equal(shifted.count, base.count)
    np.testing.assert_allclose(shifted.velocity[occ], base.velocity[occ] + s, atol=1e-9)
    grid = tuple(a + d for a, d in zip(GRID, t, strict=True))
    moved = bin_tracks(_pairs(mid + t, vel), grid, statistic="linear")
    np.testing.assert_array_equal(moved.count, base.count)
    np.testing.assert_array_equal(moved.support, base.support)
    np.testing.assert_allclose(moved.velocity[occ], base.velocity[occ], atol=1e-9)
    assert np.all(np.isnan(base.velocity[~occ]))  # empty bins stay empty


def _one_bin_grid():
    return (np.arange(5.0), np.array([0.0]), np.array([0.0]))  # cells 1 mm; bin 0: x ∈ ±0.5


def _kernel_mean(mid, vel, var, centre, cells=1.0):
    """Reference degree-0 LOESS at ``centre``: the tricube-weighted mean of the points (and its
    1σ from their variances) out to 1.1 × the 12th-nearest distance, clipped to 1.5–2 cells."""
    d = np.linalg.norm((mid - centre) / cells, axis=1)
    radius = np.clip(1.1 * np.sort(d)[min(12, len(d)) - 1], 1.5, 2.0)
    k = (1.0 - np.minimum(d / radius, 1.0) ** 3) ** 3
    return (k @ vel) / k.sum(), np.sqrt(k**2 @ var) / k.sum()


def test_thin_supports_fall_back_to_the_supports_weighted_mean(rng):
    grid = _one_bin_grid()
    cases = {
        "too few points": rng.uniform([-0.4, -0.4, -0.4], [0.4, 0.4, 0.4], (4, 3)),
        "a plane": np.c_[rng.uniform(-0.4, 0.4, (10, 2)), np.zeros(10)],
        "one side": np.c_[rng.uniform(0.1, 0.5, 10), rng.uniform(-0.4, 0.4, (10, 2))],
    }
    for name, mid in cases.items():
        vel = V0 + mid @ G.T
        sig = rng.uniform(0.01, 0.03, mid.shape)  # mm, each frame: var(velocity) = 2 σ²
        lin = bin_tracks(_pairs(mid, vel, sig), grid, statistic="linear")
        own = (mid[:, 0] < 0.5).sum()
        assert lin.count[0, 0, 0, 0] == own and lin.support[0, 0, 0, 0] == 0, name
        want, want_sig = _kernel_mean(mid, vel, 2 * sig**2, np.zeros(3))
        np.testing.assert_allclose(lin.velocity[0, 0, 0, 0], want, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(lin.sigma[0, 0, 0, 0], want_sig, rtol=1e-9, err_msg=name)
        assert np.abs(lin.velocity[0, 0, 0, 0] - V0).max() > 1e-3, name  # still biased
    # one point in bin 2 (x ∈ 1.5…2.5), off its centre, and a neighbour in bin 1 on the other
    # side: the support's mean halves the bin's own point's gradient bias
    mid = np.array([[2.3, 0.0, 0.0], [1.45, 0.05, 0.0]])
    lin = bin_tracks(_pairs(mid, V0 + mid @ G.T), grid, statistic="linear")
    own = bin_tracks(_pairs(mid, V0 + mid @ G.T), grid)
    truth = V0 + np.array([2.0, 0.0, 0.0]) @ G.T
    np.testing.assert_allclose(
        lin.velocity[0, 0, 0, 2], _kernel_mean(mid, V0 + mid @ G.T, 0 * mid, [2.0, 0, 0])[0]
    )
    bias, own_bias = (np.abs(b.velocity[0, 0, 0, 2] - truth).max() for b in (lin, own))
    assert own_bias > 0.02 and bias < 0.5 * own_bias
    # the same number of points spread around the centre is fitted, exactly
    mid = rng.uniform([-0.45] * 3, [0.45] * 3, (10, 3))
    lin = bin_tracks(_pairs(mid, V0 + mid @ G.T), grid, statistic="linear")
    assert lin.support[0, 0, 0, 0] == 10
    np.testing.assert_allclose(lin.velocity[0, 0, 0, 0], V0, atol=1e-12)


def test_inverse_variance_weights_ignore_an_imprecise_point(rng):
    mid, vel = _linear_scene(rng, 600)
    sig = np.full_like(mid, 1e-3)
    bad_mid, bad_vel = np.array([[0.1, -0.2, 0.1]]), np.array([[1.0, -1.0, 1.0]])  # far off
    both = (np.r_[mid, bad_mid], np.r_[vel, bad_vel])
    big = np.r_[sig, np.full((1, 3), 1e3)]
    kw = dict(statistic="linear", weights="inverse_variance")
    clean = bin_tracks(_pairs(mid, vel, sig), GRID, **kw)
    ivar = bin_tracks(_pairs(*both, big), GRID, **kw)
    equal = bin_tracks(_pairs(*both, big), GRID, statistic="linear")
    centre = (0, 1, 2, 2)  # the bin of the imprecise point (x = y = z = 0)
    assert ivar.count[centre] == clean.count[centre] + 1
    np.testing.assert_allclose(ivar.velocity, clean.velocity, atol=1e-9)
    assert np.abs(equal.velocity[centre] - clean.velocity[centre]).min() > 0.01


def test_sigma_matches_monte_carlo(rng):
    """The propagated 1σ of a linear bin against the scatter of the fit over noise draws."""
    mid, vel = _linear_scene(rng, 600)
    s = 0.02  # mm, each position of each frame: var(velocity) = 2 s²
    sig = np.full_like(mid, s)
    draws = []
    for _ in range(300):
        noise = rng.normal(0, s, (len(mid), 2, 3))
        tr = _pairs(mid, vel, sig)
        tr = Tracks(tr.position + noise, tr.n_detected, sigma=tr.sigma)
        draws.append(bin_tracks(tr, GRID, statistic="linear").velocity[0, 1, 2, 2])
    b = bin_tracks(_pairs(mid, vel, sig), GRID, statistic="linear")
    want = b.sigma[0, 1, 2, 2]
    assert b.count[0, 1, 2, 2] > 0 and b.support[0, 1, 2, 2] > 0  # fitted
    assert np.all(want < np.sqrt(2) * s)  # below one point's: the support averages
    # 300 draws: the sample std is within ±12 % of the truth at 3σ; noise also moves the
    # points' positions (and so the support), a second-order effect here
    np.testing.assert_allclose(np.std(draws, axis=0), want, rtol=0.15)


def test_bad_statistic_and_the_settings(tmp_path):
    mid, vel = _linear_scene(np.random.default_rng(0), 50)
    with pytest.raises(ValueError, match="statistic"):
        bin_tracks(_pairs(mid, vel), GRID, statistic="quadratic")
    with pytest.raises(ValueError, match="bin_statistic"):
        TrackSettings(bin_statistic="quadratic")
    from lffsi_jax.pipeline._config import load_run_config, track_settings

    (tmp_path / "lin.toml").write_text("[tracking]\nbin_statistic = 'linear'\n")
    cfg, _, _ = load_run_config(tmp_path / "lin.toml")
    assert track_settings(cfg).bin_statistic == "linear"
    from lffsi_jax.cli import track as cli

    parser = argparse.ArgumentParser()
    cli.add_parser(parser.add_subparsers())
    base = ["track", "v.npy", "--camera", "c.toml", "--out", "o", "--bin-statistic", "linear"]
    assert parser.parse_args(base).bin_statistic == "linear"


def test_support_round_trips_through_tracks_nc(tmp_path, rng):
    from lffsi_jax.io.tracks import read_tracks, write_tracks

    mid, vel = _linear_scene(rng, 200)
    tracks = _pairs(mid, vel)
    bins = bin_tracks(tracks, GRID, statistic="linear")
    write_tracks(tmp_path, tracks, bins, vtk=False)
    _, back = read_tracks(tmp_path / "tracks.nc")
    np.testing.assert_array_equal(back.support, bins.support)
    np.testing.assert_allclose(back.velocity, bins.velocity, rtol=1e-6)
    write_tracks(tmp_path / "m", tracks, bin_tracks(tracks, GRID), vtk=False)
    assert read_tracks(tmp_path / "m" / "tracks.nc")[1].support is None
