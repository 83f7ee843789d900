"""Tracks over time: the polynomial track fit against analytic motion, linking (identity,
crossings, gaps, translation), the global assignment against brute force, and statistics."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lffsi_jax.track import (
    Tracks,
    TrackSettings,
    assign,
    extrapolate,
    field_predictor,
    link_tracks,
    local_fit,
)

F = 10  # frames


def _shuffled(truth: np.ndarray, rng) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per-frame detections of ``truth`` (n, F, 3) in random order, and the orders."""
    orders = [rng.permutation(truth.shape[0]) for _ in range(truth.shape[1])]
    return [truth[o, t] for t, o in enumerate(orders)], orders


def _match(tracks: Tracks, truth: np.ndarray) -> np.ndarray:
    """Index of the true particle behind each track (by its first point); asserts uniqueness."""
    pr = tracks.present
    first = tracks.position[np.arange(tracks.n_tracks), np.argmax(pr, 1)]
    t0 = np.argmax(pr, 1)
    d = np.linalg.norm(truth[:, t0].transpose(1, 0, 2) - first[:, None], axis=-1)
    who = np.argmin(d, 1)
    assert np.all(d[np.arange(len(who)), who] < 1e-9)
    assert len(set(who.tolist())) == len(who)
    return who


def test_straight_lines_recovered_exactly(rng):
    n = 200
    p0 = rng.uniform(-5, 5, (n, 3))
    v = rng.normal(0, 0.1, (n, 3))  # mm/frame; nearest neighbours ≈ 0.9 mm apart
    truth = p0[:, None] + np.arange(F)[None, :, None] * v[:, None]
    tracks = link_tracks(_shuffled(truth, rng)[0], TrackSettings())
    assert tracks.n_tracks == n
    who = _match(tracks, truth)
    np.testing.assert_allclose(tracks.position, truth[who], atol=1e-12)
    pos, vel, acc = tracks.derivatives()
    np.testing.assert_allclose(pos, truth[who], atol=1e-9)
    np.testing.assert_allclose(vel, np.broadcast_to(v[who, None], vel.shape), atol=1e-9)
    np.testing.assert_allclose(acc, 0.0, atol=1e-9)
    s = tracks.statistics(4)
    assert s["unmatched_fraction"] == 0 and s["ghost_fraction"] == 0 and s["mean_length"] == F


def _gains(omega: float, h: int) -> tuple[float, float, float]:
    """The local quadratic fit over τ = −h…h of cos/sin(ωτ), in closed form: the fitted
    (position, velocity, acceleration) of R cos(ωt) at τ = 0 are (g0, g1, g2) times the true
    (R cos ωt, −Rω sin ωt, −Rω² cos ωt) (odd and even parts separate on a symmetric window)."""
    tau = np.arange(-h, h + 1.0)
    g1 = np.sum(tau * np.sin(omega * tau)) / np.sum(tau**2) / omega
    a = np.stack([np.ones_like(tau), tau**2], 1)
    c0, c2 = np.linalg.lstsq(a, np.cos(omega * tau), rcond=None)[0]
    return c0, g1, 2 * c2 / -(omega**2)


def test_circular_tracks_recovered_exactly(rng):
    n, r, om = 12, 2.0, 0.15  # 12 particles on one circle, 0.3 mm/frame, 1 mm apart
    phase = 2 * np.pi * np.arange(n) / n
    t = np.arange(F)
    ang = phase[:, None] + om * t[None]
    z = rng.uniform(-1, 1, n)[:, None] + 0.05 * t[None]
    truth = np.stack([r * np.cos(ang), r * np.sin(ang), z], -1)
    tracks = link_tracks(_shuffled(truth, rng)[0], TrackSettings())
    who = _match(tracks, truth)
    np.testing.assert_allclose(tracks.position, truth[who], atol=1e-12)
    pos, vel, acc = tracks.derivatives()
    g0, g1, g2 = _gains(om, 2)
    a = ang[who][:, 2:-2]  # full windows
    ex = np.stack([g0 * r * np.cos(a), g0 * r * np.sin(a)], -1)
    ev = np.stack([-g1 * r * om * np.sin(a), g1 * r * om * np.cos(a)], -1)
    ea = np.stack([-g2 * r * om**2 * np.cos(a), -g2 * r * om**2 * np.sin(a)], -1)
    np.testing.assert_allclose(pos[:, 2:-2, :2], ex, atol=1e-9)
    np.testing.assert_allclose(vel[:, 2:-2, :2], ev, atol=1e-9)
    np.testing.assert_allclose(acc[:, 2:-2, :2], ea, atol=1e-9)
    np.testing.assert_allclose(vel[..., 2], 0.05, atol=1e-9)  # linear in z: exact
    # the closed-form gains are close to 1 (a real fit, not a rescaled one): O(ω²) errors
    assert abs(g1 - 1) < 0.02 and abs(g2 - 1) < 0.05 and 0.99 < g0 <= 1


def test_crossing_streams_do_not_swap(rng):
    """Interleaved layers moving at ±0.4 mm/frame along x, 0.15 mm apart: nearest neighbours
    would swap partners; polynomial prediction and one-to-one assignment keep them."""
    n = 60
    y = 0.15 * np.arange(n)
    sign = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    x0 = rng.uniform(-0.3, 0.3, n) - sign * 1.8  # the layers cross half-way
    t = np.arange(F)
    truth = np.stack(
        [
            x0[:, None] + 0.4 * sign[:, None] * t,
            np.broadcast_to(y[:, None], (n, F)),
            np.zeros((n, F)),
        ],
        -1,
    )
    nn = np.argmin(np.linalg.norm(truth[:, 5][:, None] - truth[None, :, 6], axis=-1), 1)
    assert np.any(nn != np.arange(n))  # the case is hard: nearest neighbours do swap

    def flow(xyz):  # the field's displacement at the start, as from MART + PIV
        return np.stack([0.4 * np.sign(-xyz[:, 0]), 0 * xyz[:, 0], 0 * xyz[:, 0]], -1)

    tracks = link_tracks(_shuffled(truth, rng)[0], TrackSettings(), predictor=flow)
    who = _match(tracks, truth)
    assert tracks.n_tracks == n
    np.testing.assert_allclose(tracks.position, truth[who], atol=1e-12)


def test_a_missing_frame_is_bridged(rng):
    n = 50
    p0 = rng.uniform(-3, 3, (n, 3))
    v = rng.normal(0, 0.08, (n, 3))
    truth = p0[:, None] + np.arange(F)[None, :, None] * v[:, None]
    dets = _shuffled(truth, rng)[0]
    dets[5] = truth[1:, 5]  # particle 0 is missed in frame 5
    tracks = link_tracks(dets, TrackSettings(max_gap=1))
    who = _match(tracks, truth)
    assert tracks.n_tracks == n
    k = int(np.flatnonzero(who == 0)[0])
    assert np.all(np.isnan(tracks.position[k, 5]))
    np.testing.assert_allclose(np.delete(tracks.position[k], 5, 0), np.delete(truth[0], 5, 0))
    assert tracks.lengths()[k] == F
    # without bridging the track breaks in two
    assert link_tracks(dets, TrackSettings(max_gap=0)).n_tracks == n + 1


@given(
    offset=st.tuples(*(st.floats(-50, 50, allow_nan=False) for _ in range(3))),
    seed=st.integers(0, 2**16),
)
def test_translating_the_scene_translates_the_tracks(offset, seed):
    rng = np.random.default_rng(seed)
    n = 40
    p0 = rng.uniform(-3, 3, (n, 3))
    v = rng.normal(0, 0.15, (n, 3))
    a = rng.normal(0, 0.01, (n, 3))
    t = np.arange(6)[None, :, None]
    truth = p0[:, None] + t * v[:, None] + 0.5 * t**2 * a[:, None]
    dets = _shuffled(truth, rng)[0]
    s = TrackSettings(search_radius_mm=0.4, init_radius_mm=1.0)
    ref = link_tracks(dets, s)
    moved = link_tracks([d + np.asarray(offset) for d in dets], s)
    np.testing.assert_array_equal(moved.present, ref.present)
    np.testing.assert_allclose(moved.position, ref.position + np.asarray(offset), atol=1e-9)
    np.testing.assert_allclose(moved.velocity(), ref.velocity(), atol=1e-7)


@given(
    m=st.sampled_from([1, 2, 3, 4]),
    n=st.sampled_from([1, 2, 3, 4]),
    seed=st.integers(0, 2**16),
)
def test_assignment_is_the_cheapest_one_to_one_pairing(m, n, seed):
    """Against brute force over every partial one-to-one pairing (unpaired rows/columns: 1)."""
    rng = np.random.default_rng(seed)
    edge = rng.random((m, n)) < 0.6
    cost = np.where(edge, rng.random((m, n)), np.inf)
    i, j = np.nonzero(edge)
    match = assign(i, j, cost[i, j], m, n)

    def total(pairs):
        return sum(cost[a, b] for a, b in pairs) + (m - len(pairs)) + (n - len(pairs))

    candidates = (
        list(zip(rows, cols, strict=True))
        for k in range(min(m, n) + 1)
        for rows in itertools.combinations(range(m), k)
        for cols in itertools.permutations(range(n), k)
    )
    best = min(total(p) for p in candidates if all(edge[a, b] for a, b in p))
    got = [(a, b) for a, b in enumerate(match) if b >= 0]
    assert all(edge[a, b] for a, b in got) and len({b for _, b in got}) == len(got)
    assert total(got) == pytest.approx(best, abs=1e-12)


def test_extrapolation_of_a_quadratic_is_exact(rng):
    c = rng.normal(size=(3, 5, 3))  # 5 tracks: p(t) = c0 + c1 t + c2 t²
    t = np.arange(6.0)
    p = c[0][:, None] + c[1][:, None] * t[:, None] + c[2][:, None] * t[:, None] ** 2
    window = p[:, :4].copy()
    window[1, 0] = np.nan  # a gap still leaves three samples
    pred, count = extrapolate(window, np.array([1, 2, 1, 1, 1]), order=2)
    truth = p[np.arange(5), [4, 5, 4, 4, 4]]
    np.testing.assert_allclose(pred, truth, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(count, [4, 3, 4, 4, 4])
    # two samples: the degree drops to a line
    pred, _ = extrapolate(window[:, 2:], np.ones(5), order=2)
    np.testing.assert_allclose(pred, 2 * p[:, 3] - p[:, 2], atol=1e-9)


def test_fit_is_nan_where_it_cannot_be_made():
    p = np.full((1, 6, 3), np.nan)
    p[0, :2] = [[0, 0, 0], [1, 0, 0]]  # two samples: too few for a quadratic, a line
    _, vel, acc = local_fit(p, np.arange(6.0))
    np.testing.assert_allclose(vel[0, :2], [[1, 0, 0]] * 2)
    assert np.all(np.isnan(acc))  # a line has no acceleration to report
    vel = local_fit(p, np.arange(6.0), order=1, half_window=1)[1]
    np.testing.assert_allclose(vel[0, :2], [[1, 0, 0]] * 2)
    assert np.all(np.isnan(vel[0, 2:]))  # absent frames: no extrapolation
    p[0, 1] = np.nan  # one sample: no fit at all
    assert np.all(np.isnan(local_fit(p, np.arange(6.0))[1]))


def test_statistics_of_ghosts_and_unmatched(rng):
    n = 20
    p0 = rng.uniform(-3, 3, (n, 3)) * np.array([1, 1, 0])  # one plane, z = 0
    truth = p0[:, None] + 0.05 * np.arange(F)[None, :, None]
    dets = [np.concatenate([truth[:, t], [[50 + 10 * t, 0, 0]]]) for t in range(F)]  # + noise
    dets[3] = np.concatenate([dets[3], [[0, 0, 20]]])
    dets[4] = np.concatenate([dets[4], [[0, 0, 20.01]]])  # a two-frame ghost
    s = link_tracks(dets, TrackSettings(min_length=4)).statistics(4)
    assert s["n_tracks"] == n + 1 and s["n_long_tracks"] == n
    assert s["ghost_fraction"] == pytest.approx(1 / (n + 1))
    assert s["unmatched_fraction"] == pytest.approx(F / (n * F + F + 2))
    assert s["length_histogram"][F - 1] == n and s["length_histogram"][1] == 1


def test_field_predictor_interpolates_a_vector_field():
    from lffsi_jax.flow import VectorField

    x, y, z = np.linspace(-2, 2, 5), np.linspace(-1, 1, 3), np.linspace(-1, 1, 4)
    zz, yy, xx = np.meshgrid(z, y, x, indexing="ij")
    vel = np.stack([0.1 * xx + 0.2, 0.3 * yy, -0.05 * zz], -1)  # linear: trilinear is exact
    f = VectorField(x, y, z, vel, np.ones(zz.shape), np.ones(zz.shape, bool))
    pts = np.array([[0.3, -0.2, 0.1], [1.9, 0.7, -0.9], [5.0, 0.0, 0.0]])
    got = field_predictor(f)(pts)
    inside = np.clip(pts, [-2, -1, -1], [2, 1, 1])
    want = np.stack([0.1 * inside[:, 0] + 0.2, 0.3 * inside[:, 1], -0.05 * inside[:, 2]], -1)
    np.testing.assert_allclose(got, want, atol=1e-12)


@pytest.mark.parametrize(
    "kw, word",
    [
        ({"search_radius_mm": 0.0}, "search_radius_mm"),
        ({"min_length": 1}, "min_length"),
        ({"velocity_order": 5}, "velocity_order"),
    ],
)
def test_bad_settings_name_the_setting(kw, word):
    with pytest.raises(ValueError, match=word):
        TrackSettings(**kw)


def test_bad_positions_name_the_frame():
    with pytest.raises(ValueError, match="frame 1"):
        link_tracks([np.zeros((3, 3)), np.zeros((3, 2))])
    with pytest.raises(ValueError, match="two frames"):
        link_tracks([np.zeros((3, 3))])
