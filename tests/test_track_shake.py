"""Ghost culling by support across views, and one Shake-The-Box frame (``track._shake``): a
candidate at the crossing of two real particles' lines of sight (the ghost a MART volume grows
there) is dropped by the support test once the real particles are in the scene, while every real
particle stays; in ``shake_frame`` the known particles are refined, new candidates come from the
residual views, and known and new are fitted together.

Six candidates in every fit, the views and settings of ``test_track_fit.py`` (one compilation)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from lffsi_jax.flow import RayProjector, VolumeGrid, particle_views, particle_volume
from lffsi_jax.optics import crop, imperx_b6620
from lffsi_jax.track import LocateSettings, refine_particles
from lffsi_jax.track._shake import shake_frame

CAM = crop(imperx_b6620(), 32, 32)  # 0.154 mm lenslets in object space
PROJ = RayProjector(CAM)
U = np.arange(-4.0, 5.0, 2.0, dtype=np.float32)
UV = np.stack(np.meshgrid(U, U, indexing="xy"), -1).reshape(-1, 2)  # 25 views
# A and B: 1.5 lenslets apart laterally, 3 mm apart in depth; C, D, E isolated
REAL = np.array(
    [
        [-0.115, 0.0, -2.0],
        [0.115, 0.0, 1.0],
        [1.2, 1.0, 0.5],
        [-1.2, 1.1, -1.0],
        [1.1, -1.2, 2.0],
    ],
    np.float32,
)
INTENSITY = np.full(5, 2.0, np.float32)
VIEWS = particle_views(PROJ, UV, (32, 32), REAL, INTENSITY, sigma_px=0.8, radius=4)
LEFT, RIGHT = 10, 14  # the views at u = −4 and +4 px (v = 0)


def _st(p, k):
    return np.asarray(PROJ(np.asarray(p, np.float32)[None], UV[k]))[0]


def _ghost() -> np.ndarray:
    """The point on A's line of sight in the left view and on B's in the right one."""

    def miss(g):
        return np.concatenate(
            [_st(g, LEFT) - _st(REAL[0], LEFT), _st(g, RIGHT) - _st(REAL[1], RIGHT)]
        )

    sol = least_squares(miss, REAL[:2].mean(0))
    assert np.abs(sol.fun).max() < 1e-3  # a true crossing
    return sol.x.astype(np.float32)


GHOST = _ghost()


def test_the_ghost_lies_on_both_lines_of_sight():
    # it looks like A in the left view and like B in the right one, and lies far from both
    assert np.allclose(_st(GHOST, LEFT), _st(REAL[0], LEFT), atol=1e-3)
    assert np.allclose(_st(GHOST, RIGHT), _st(REAL[1], RIGHT), atol=1e-3)
    assert np.min(np.linalg.norm(REAL[:2] - GHOST, axis=1)) > 0.5


def test_support_drops_the_ghost_and_keeps_every_real_particle():
    start = np.concatenate([REAL + np.float32([0.01, -0.01, 0.1]), GHOST[None]])
    fit = refine_particles(VIEWS, UV, PROJ, start, LocateSettings())
    valid = np.asarray(fit.valid)
    assert np.all(valid[:5]) and not valid[5], (valid, np.asarray(fit.support))
    # the real ones at the truth (measured ≤ 1e-4 mm; the ghost's faded light costs them little)
    assert np.abs(np.asarray(fit.xyz)[:5] - REAL).max(axis=0).tolist() < [1e-3, 1e-3, 1e-2]
    # the ghost is unsupported: in at most a few views is any of its light left
    assert int(fit.support[5]) < LocateSettings().views_needed(len(UV))


def test_shake_frame_finds_the_new_particle_not_the_ghost():
    """Known: A, B, D, E (and two duplicate predictions of A and B, drawn onto them); the
    residual views hold C alone, their MART volume (here: blobs at C and at the ghost, as a
    MART of few particles still grows one) gives two candidates; the joint fit keeps C."""
    grid = VolumeGrid.from_bounds((-2.4, 2.4, -2.4, 2.4, -3.0, 3.0), 0.15)
    lo, hi = np.asarray(grid.bounds(), float).T
    seen = []

    def volume_of(residual):
        seen.append(residual)
        pts = REAL if residual is None else np.stack([REAL[2], GHOST])
        return np.asarray(particle_volume(grid, pts))

    known = REAL[[0, 1, 3, 4, 0, 1]] + np.float32([0.02, -0.02, 0.2])
    known[4:] += np.float32([0.01, 0.01, -0.1])
    kept = shake_frame(
        np.asarray(VIEWS),
        UV,
        PROJ,
        LocateSettings(),
        known,
        np.full(6, 0.5),
        volume_of=volume_of,
        grid=grid,
        inside=lambda x: np.all((x >= lo) & (x <= hi), axis=1),
        same=0.3,
        sep=0.075,
    )
    xyz = np.asarray(kept.xyz)
    assert len(seen) == 1 and seen[0] is not None  # only the residual views were reconstructed
    # the residual views hold C's light, and none of the known particles'
    res = seen[0]
    assert res.max() > 0.5 * float(np.max(VIEWS)) and np.abs(res).max() == res.max()
    assert len(xyz) == 5, xyz
    np.testing.assert_allclose(xyz[:4], REAL[[0, 1, 3, 4]], atol=1e-2)
    np.testing.assert_allclose(xyz[4], REAL[2], atol=1e-2)


def test_merged_pair_is_culled_by_its_intensity():
    """Two particles 0.15 mm apart in depth on one line of sight are fitted as one (its light
    twice a particle's); ``unmerged`` at 1.5 × the frame's median drops it, keeps the others."""
    from lffsi_jax.track._shake import unmerged

    pair = np.array([[-1.2, 1.1, -1.0], [-1.2, 1.1, -0.85]], np.float32)
    real = np.concatenate([REAL[[0, 2, 4]], np.float32([[0.6, -0.6, 0.0]]), pair])
    views = particle_views(PROJ, UV, (32, 32), real, np.full(6, 2.0, np.float32), sigma_px=0.8)
    start = real + np.float32([0.01, -0.01, 0.1])
    start[5] = start[4] + np.float32([0.0, 0.0, 0.01])  # both starts on the pair: one merged fit
    fit = refine_particles(views, UV, PROJ, start, LocateSettings())
    valid = np.asarray(fit.valid)
    inten = np.asarray(fit.intensity)
    assert valid[:4].all() and valid[4:].sum() == 1, valid  # one of the pair's starts survives
    merged = 4 + int(np.argmax(valid[4:]))
    assert inten[merged] > 1.7 * np.median(inten[:4]), inten  # measured ≈ 2×: the pair's light
    keep = unmerged(inten[valid], 1.5)
    assert keep.sum() == 4 and not keep[-1]
    assert unmerged(inten[valid], 0.0).all()  # off
    np.testing.assert_array_equal(
        unmerged(np.array([1.0, 1.1, 0.9, 2.2, 1.0]), 1.5), [1, 1, 1, 0, 1]
    )
