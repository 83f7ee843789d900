"""Joint fit of clusters of overlapping particles (``LocateSettings(cluster=4)``,
``track._joint``): two particles whose images overlap, fitted one by one, stay biased by each
other after two sweeps, jointly they are recovered; the joint covariance's 1σ covers the
errors under a known pixel noise as often as a Gaussian's (68 %); the cluster grouping.

All fits share one compilation (``cluster`` static; ``cluster_px`` and ``sweeps`` traced:
``cluster_px = 0`` forms no cluster, the one-by-one fit of the same program)."""

from __future__ import annotations

import jax
import numpy as np

from lffsi_jax.flow import RayProjector, particle_views
from lffsi_jax.optics import crop, imperx_b6620
from lffsi_jax.track import LocateSettings, refine_particles
from lffsi_jax.track._cluster import clusters

CAM = crop(imperx_b6620(), 32, 32)  # 0.154 mm lenslets in object space
PROJ = RayProjector(CAM)
U = np.arange(-4.0, 5.0, 2.0, dtype=np.float32)
UV = np.stack(np.meshgrid(U, U, indexing="xy"), -1).reshape(-1, 2)  # 25 views
# particle 1 sits 2 lenslets beside particle 0 and 1.5 mm behind it: their images overlap
XYZ = np.array(
    [
        [-1.213, -0.587, -2.468],
        [-0.913, -0.487, -0.968],
        [1.187, -0.574, 2.812],
        [-1.226, 0.618, 0.429],
        [0.033, 0.652, -1.276],
        [1.219, 0.583, -0.161],
    ],
    np.float32,
)
INTENSITY = np.array([2.0, 1.5, 2.5, 1.8, 2.2, 3.0], np.float32)
SIGMA = 0.8
VIEWS = particle_views(PROJ, UV, (32, 32), XYZ, INTENSITY, sigma_px=SIGMA, radius=4)
START = XYZ + np.float32([0.03, -0.03, 0.3])


def _settings(**kw):
    return LocateSettings(cluster=4, **kw)


def test_joint_fit_resolves_overlapping_particles():
    alone = refine_particles(VIEWS, UV, PROJ, START, _settings(sweeps=2, cluster_px=0.0))
    joint = refine_particles(VIEWS, UV, PROJ, START, _settings(sweeps=2))
    e_alone = np.abs(np.asarray(alone.xyz) - XYZ)
    e_joint = np.abs(np.asarray(joint.xyz) - XYZ)
    # measured: one by one 0.023 / 0.012 / 0.027 mm (x, y, z) after 1 sweep, 0.015 / 0.005 /
    # 0.015 after 2 (≈ 0.8× per sweep); jointly ≤ 3e-7 mm laterally, 1.3e-5 mm in depth after
    # either (float32, LM stops at 1e-5 px steps; 7 mm of depth per px of image motion)
    assert e_alone[:2].max() > 5e-3, e_alone[:2]
    assert np.all(e_joint[:2].max(axis=0) <= [2e-5, 2e-5, 2e-4]), e_joint[:2]
    # the isolated ones alike either way
    assert np.all(e_joint[2:] <= [2e-5, 2e-5, 5e-4]) and np.all(e_alone[2:] <= [2e-5, 2e-5, 5e-4])
    assert np.all(np.asarray(joint.valid))
    np.testing.assert_allclose(np.asarray(joint.intensity), INTENSITY, rtol=1e-3)


def test_joint_covariance_covers_one_sigma_under_known_noise():
    """Fraction of errors inside the fitted 1σ under Gaussian pixel noise: 68 % in a binomial
    band, the overlapping pair (joint covariance) and the isolated ones alike."""
    noise = 0.02 * float(np.max(VIEWS))
    z = []
    for k in range(30):
        v = VIEWS + noise * jax.random.normal(jax.random.key(k), VIEWS.shape)
        f = refine_particles(v, UV, PROJ, START, _settings(sweeps=2))
        z.append((np.asarray(f.xyz) - XYZ) / np.asarray(f.std()))
    z = np.stack(z)  # (30 draws, 6 particles, 3 axes)
    inside = np.abs(z) <= 1.0
    # 540 z-scores: binomial σ of a 68 % fraction √(0.68 · 0.32 / 540) = 2.0 %; ± 3σ
    assert abs(inside.mean() - 0.683) <= 0.06, inside.mean()
    # the pair alone (180: σ 3.5 %, ± 3σ); a covariance off by 2× in variance covers 52 % or
    # 84 % and fails
    assert abs(inside[:, :2].mean() - 0.683) <= 0.105, inside[:, :2].mean()
    sd = z[:, :2].reshape(-1, 3).std(axis=0)
    assert np.all((sd > 0.7) & (sd < 1.4)), sd


def test_clusters_group_only_overlapping_particles(rng):
    st = rng.uniform(0, 40, (30, 1, 2)) + rng.uniform(-1, 1, (1, 9, 2))  # 30 particles, 9 views
    order = rng.permutation(30)
    singles, joint = clusters(st, order, 6.0, 8.0, 4)
    near = np.abs(st[:, None] - st[None]).max(-1).min(-1)  # (30, 30) px
    np.fill_diagonal(near, np.inf)
    members = np.concatenate([singles[singles < 30], joint[joint < 30]])
    np.testing.assert_array_equal(np.sort(members), np.arange(30))  # each particle once
    one = singles[singles < 30]
    assert near[np.ix_(one, one)].min() > 6.0  # two singles never overlap (they'd be joined)
    units = [c[c < 30] for g in joint for c in g if np.any(c < 30)]
    assert all(2 <= len(c) <= 4 for c in units)
    for g in joint:  # clusters fitted at once never touch
        m = [c[c < 30] for c in g if np.any(c < 30)]
        for i in range(len(m)):
            for j in range(i + 1, len(m)):
                assert near[np.ix_(m[i], m[j])].min() > 8.0
    assert joint.shape[0] % 8 == 0 and joint.shape[1] % 8 == 0 and joint.shape[2] == 4
