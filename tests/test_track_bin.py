"""Eulerian bins of track velocities against ``numpy.histogramdd``, and the track files
(``tracks.nc`` round trip, ``tracks.vtp`` polylines)."""

from __future__ import annotations

import numpy as np
import pytest

from lffsi_jax.io.tracks import read_tracks, write_tracks
from lffsi_jax.track import Tracks, bin_edges, bin_tracks

F = 6


def _tracks(rng, n=400, gaps=True) -> tuple[Tracks, np.ndarray]:
    """Tracks with constant velocity (so the half-way fit is exact), some with a gap."""
    p0 = rng.uniform([-3, -2, -1.5], [3, 2, 1.5], (n, 3))
    v = rng.normal(0, 0.2, (n, 3))
    pos = p0[:, None] + np.arange(F)[None, :, None] * v[:, None]
    if gaps:
        pos[rng.random((n, F)) < 0.1] = np.nan
    return Tracks(pos, np.full(F, n)), v


def test_bins_match_histogramdd(rng):
    tracks, v = _tracks(rng)
    x, y, z = np.linspace(-2.5, 2.5, 6), np.linspace(-1.5, 1.5, 4), np.linspace(-1, 1, 3)
    bins = bin_tracks(tracks, (x, y, z))
    edges = [bin_edges(a) for a in (z, y, x)]
    mid = 0.5 * (tracks.position[:, 1:] + tracks.position[:, :-1])  # (n, P, 3)
    for p in range(F - 1):
        # independent: points of the pair = tracks present at both frames with a full fit
        fitted = np.isfinite(tracks.pair_points()[1][:, p, 0])
        ok = np.all(np.isfinite(mid[:, p]), -1) & fitted
        pts = mid[ok, p][:, ::-1]
        count, _ = np.histogramdd(pts, bins=edges)
        np.testing.assert_array_equal(bins.count[p], count)
        for c in range(3):
            s, _ = np.histogramdd(pts, bins=edges, weights=v[ok, c])
            with np.errstate(invalid="ignore"):
                np.testing.assert_allclose(bins.velocity[p, ..., c], s / count, atol=1e-12)
    assert (bins.count > 0).mean() > 0.9  # a populated grid, not a trivial one


def test_ensemble_bins_pool_the_pairs(rng):
    tracks = _tracks(rng, gaps=False)[0]
    grid = (np.array([-1.0, 1.0]), np.array([0.0]), np.array([0.0]))
    bins = bin_tracks(tracks, grid)
    vel, count = bins.ensemble()
    np.testing.assert_array_equal(count, bins.count.sum(0))
    want = np.nansum(bins.velocity * bins.count[..., None], 0) / count[..., None]
    np.testing.assert_allclose(vel, want)


def test_short_tracks_are_left_out(rng):
    tracks, _ = _tracks(rng, n=50, gaps=False)
    short = np.full((1, F, 3), np.nan)
    short[0, 2:4] = 0.0
    both = Tracks(np.concatenate([tracks.position, short]), tracks.n_detected)
    grid = (np.linspace(-3, 3, 4),) * 3
    a = bin_tracks(both, grid, min_length=4)
    b = bin_tracks(tracks, grid, min_length=4)
    np.testing.assert_array_equal(a.count, b.count)


def test_a_bridged_four_frame_track_fills_a_bin():
    # the pattern `lffsi run` gave (5 frames, one gap bridged): 4 frames long, three samples,
    # only frames 3, 4 adjacent; a quadratic needs three samples within ±2 frames of 3.5, so
    # before the fit lowered its degree this track left no bin point (0 filled bins)
    v = np.array([0.3, -0.1, 0.05])
    pos = np.full((1, 5, 3), np.nan)
    for t in (1, 3, 4):
        pos[0, t] = [0.1, 0.2, 0.0] + t * v
    tracks = Tracks(pos, np.ones(5, int))
    assert tracks.statistics(4)["n_long_tracks"] == 1
    grid = (np.linspace(-1.5, 1.5, 4),) * 3
    bins = bin_tracks(tracks, grid, min_length=4)
    assert bins.count.sum() == 1 and bins.count[3].sum() == 1  # the pair (3, 4)
    np.testing.assert_allclose(bins.velocity[3][bins.count[3] > 0][0], v, atol=1e-12)


def test_outer_cells_reach_the_volume():
    # lffsi run's bridged track lay at y = -1.59 mm: outside the cells around its PIV vectors
    # (y -0.9, 0, 0.9: faces ±1.35) but inside the volume (±1.8) their windows cover
    pos = np.full((1, 5, 3), np.nan)
    pos[0, 3:] = [[-1.58, -1.60, -0.98], [-1.15, -1.59, -0.78]]
    tracks = Tracks(pos, np.ones(5, int))
    grid = (np.array([-1.35, -0.45, 0.45, 1.35]), np.array([-0.9, 0.0, 0.9]), np.array([0.0]))
    assert bin_tracks(tracks, grid).count.sum() == 0
    box = [[-2.4, 2.4], [-1.8, 1.8], [-2.0, 2.0]]
    bins = bin_tracks(tracks, grid, bounds=box)
    assert bins.count[3, 0, 0, 0] == 1 and bins.count.sum() == 1  # the corner cell
    np.testing.assert_allclose(bin_edges(grid[1], (-1.8, 1.8)), [-1.8, -0.45, 0.45, 1.8])
    np.testing.assert_allclose(bin_edges(grid[1], (-1.0, 1.0)), [-1.35, -0.45, 0.45, 1.35])


def test_bad_grid_is_refused(rng):
    tracks, _ = _tracks(rng, n=5)
    with pytest.raises(ValueError, match="x, y, z"):
        bin_tracks(tracks, np.zeros(3))
    with pytest.raises(ValueError, match="increase"):
        bin_tracks(tracks, (np.array([1.0, 0.0]), np.zeros(1), np.zeros(1)))


def test_track_files_round_trip(rng, tmp_path):
    import pyvista as pv

    tracks, _ = _tracks(rng, n=30)
    bins = bin_tracks(tracks, (np.linspace(-2, 2, 3), np.linspace(-1, 1, 2), np.zeros(1)))
    written = write_tracks(tmp_path, tracks, bins, attrs={"ghost_fraction": 0.1, "h": [1, 2]})
    assert [p.name for p in written] == ["tracks.nc", "tracks.vtp"]
    back, bback = read_tracks(tmp_path / "tracks.nc")
    np.testing.assert_allclose(back.position, tracks.position, rtol=1e-6)  # float32 on disk
    np.testing.assert_array_equal(back.n_detected, tracks.n_detected)
    np.testing.assert_allclose(bback.velocity, bins.velocity, rtol=1e-6)
    np.testing.assert_array_equal(bback.count, bins.count)
    np.testing.assert_allclose(bback.x, bins.x)
    poly = pv.read(tmp_path / "tracks.vtp")
    present = tracks.present
    assert poly.n_points == present.sum()
    assert poly.n_lines == int((present.sum(1) >= 2).sum())
    # each polyline runs through one track's points in frame order
    lines = poly.lines
    k = int(poly.point_data["track"][lines[1]])
    ids = lines[1 : 1 + lines[0]]
    np.testing.assert_allclose(poly.points[ids], tracks.position[k][present[k]], rtol=1e-6)
    assert np.all(np.diff(poly.point_data["frame"][ids]) > 0)
    _, vel, _ = tracks.derivatives()
    np.testing.assert_allclose(
        poly.point_data["velocity"][ids], np.nan_to_num(vel[k][present[k]]), rtol=1e-5, atol=1e-6
    )


def test_no_tracks_still_write_both_files(tmp_path):
    import pyvista as pv

    empty = Tracks(np.zeros((0, F, 3)), np.zeros(F, int))
    bins = bin_tracks(empty, (np.linspace(-2, 2, 3), np.linspace(-1, 1, 2), np.zeros(1)))
    write_tracks(tmp_path, empty, bins)
    assert read_tracks(tmp_path / "tracks.nc")[0].position.shape == (0, F, 3)
    assert pv.read(tmp_path / "tracks.vtp").n_points == 0
    assert np.all(bins.count == 0)


def test_reading_a_wrong_file_names_it(tmp_path):
    (tmp_path / "x.nc").write_bytes(b"not netcdf")
    with pytest.raises(ValueError, match=r"x\.nc"):
        read_tracks(tmp_path / "x.nc")
    with pytest.raises(FileNotFoundError, match=r"nothing\.nc"):
        read_tracks(tmp_path / "nothing.nc")
