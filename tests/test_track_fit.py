"""Particle refinement by analysis-by-synthesis (``track.refine_particles``): recovery of known
positions from rendered views, the residual's gradient against finite differences, the
covariance against the scatter of errors under noise, overlap sweeps, ghost culling, and no
recompilation when float settings change.

All fits share one compilation: the same camera, 25 views, 6 particles and static settings
(``refine`` below is guarded by ``assert_max_traces(max_traces=1)`` for the whole module)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _helpers import TRACK_CAM, TRACK_INTENSITY, TRACK_UV, TRACK_XYZ

from lffsi_jax.flow import RayProjector, VolumeGrid, particle_views, particle_volume
from lffsi_jax.track import LocateSettings, ParticleFit, locate_particles, refine_particles
from lffsi_jax.track import _fit as fit_mod
from lffsi_jax.track._colour import colour_groups
from lffsi_jax.track._model import patch_pixels, project_views

CAM, UV, XYZ, INTENSITY = TRACK_CAM, TRACK_UV, TRACK_XYZ, TRACK_INTENSITY
PROJ = RayProjector(CAM)
SIGMA = 0.8  # image σ of the rendered views, lenslets (the fit starts at 0.7)
# the render's truncation (radius 4) lies outside the fit's patch (radius 3): no model mismatch
VIEWS = particle_views(PROJ, UV, (32, 32), XYZ, INTENSITY, sigma_px=SIGMA, radius=4)
START = XYZ + np.random.default_rng(1).normal(0, [0.05, 0.05, 0.5], (6, 3)).astype(np.float32)


@pytest.fixture(scope="module")
def refine():
    """``refine_particles`` with its jitted body guarded: a second trace raises."""
    mp = pytest.MonkeyPatch()
    mp.setattr(
        fit_mod,
        "_refine",
        eqx.filter_jit(eqx.debug.assert_max_traces(fit_mod._refine.__wrapped__, max_traces=1)),
    )
    yield refine_particles
    mp.undo()


def test_recovers_known_positions(refine):
    f = refine(VIEWS, UV, PROJ, START, LocateSettings())
    assert isinstance(f, ParticleFit) and len(f) == 6
    err = np.abs(np.asarray(f.xyz) - XYZ)
    # measured: ≤ 1e-6 mm laterally, 2e-5 mm in depth (float32; LM stops at 1e-5 px steps,
    # 7 mm of depth per px of image motion); the tolerances keep 5–25× margin
    tol = np.array([2e-5, 2e-5, 5e-4])
    assert np.all(err <= tol), err
    # trivial answers fail: the start, and the nearest 0.1 mm voxel centre
    assert np.all(np.abs(START - XYZ).max(axis=0) > 10 * tol)
    assert np.all(np.abs(np.round(XYZ / 0.1) * 0.1 - XYZ).max(axis=0) > 10 * tol)
    np.testing.assert_allclose(np.asarray(f.intensity), INTENSITY, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(f.sigma_px), SIGMA, rtol=1e-4)
    assert np.all(np.asarray(f.valid)) and np.all(np.asarray(f.support) == 25)
    assert float(jnp.max(f.residual)) < 1e-4 * float(jnp.max(VIEWS))


def test_covariance_matches_error_scatter(refine):
    """z-scores (error / fitted 1σ) under Gaussian noise have unit spread per axis."""
    noise = 0.02 * float(jnp.max(VIEWS))
    z = []
    for k in range(30):
        v = VIEWS + noise * jax.random.normal(jax.random.key(k), VIEWS.shape)
        f = refine(v, UV, PROJ, START, LocateSettings(sweeps=2))  # isolated: 2 sweeps suffice
        z.append((np.asarray(f.xyz) - XYZ) / np.asarray(f.std()))
    z = np.concatenate(z)  # (180, 3)
    sd = z.std(axis=0)
    # measured std 1.02, 0.97, 1.14 (180 samples: standard error 0.05 each); a covariance off
    # by 2× in variance (std 0.71 or 1.41) fails
    assert np.all((sd > 0.8) & (sd < 1.3)), sd
    assert np.all(np.abs(z.mean(axis=0)) < 0.4), z.mean(axis=0)


def test_overlapping_particles_need_sweeps(refine):
    """Two particles 2 lenslets apart: one sweep leaves them biased by each other; the
    Shake-The-Box sweeps (fit against the views minus the other particles) separate them."""
    xyz = XYZ.copy()
    xyz[1] = xyz[0] + np.array([0.3, 0.1, 1.5], np.float32)
    views = particle_views(PROJ, UV, (32, 32), xyz, INTENSITY, sigma_px=SIGMA, radius=4)
    start = xyz + np.float32([0.03, -0.03, 0.3])
    one = refine(views, UV, PROJ, start, LocateSettings(sweeps=1))
    many = refine(views, UV, PROJ, start, LocateSettings(sweeps=32))
    e1 = np.abs(np.asarray(one.xyz) - xyz)[:2].max()
    e32 = np.abs(np.asarray(many.xyz) - xyz)[:2].max()
    # measured: the error shrinks ≈ 0.8× per sweep here (0.019 mm after 4 sweeps, 0.007 after
    # 8, 4e-5 after 32); 32 sweeps must beat 1 by 100× and reach 5e-4 mm
    assert e32 < 0.01 * e1 and e32 < 5e-4, (e1, e32)


def test_ghost_without_light_is_culled(refine):
    start = START.copy()
    start[3] = np.array([0.6, 0.01, 0.5], np.float32)  # no particle there (its own is removed)
    views = particle_views(
        PROJ, UV, (32, 32), np.delete(XYZ, 3, 0), np.delete(INTENSITY, 3), sigma_px=SIGMA, radius=4
    )
    f = refine(views, UV, PROJ, start, LocateSettings())
    valid, support = np.asarray(f.valid), np.asarray(f.support)
    assert not valid[3] and support[3] < 5, (valid, support)
    assert np.all(np.delete(valid, 3)) and np.all(np.delete(support, 3) == 25)
    err = np.abs(np.delete(np.asarray(f.xyz), 3, 0) - np.delete(XYZ, 3, 0))
    assert np.all(err <= np.array([2e-5, 2e-5, 5e-4])), err


def test_duplicate_candidate_is_culled(refine):
    """Two candidates on one particle (e.g. two maxima along an elongated MART particle): the
    brighter takes its light, the other is invalid; the rest is unaffected."""
    start = START.copy()
    start[5] = XYZ[0] + np.float32([0.02, -0.02, 0.8])  # particle 5's own candidate is lost
    views = particle_views(PROJ, UV, (32, 32), XYZ[:5], INTENSITY[:5], sigma_px=SIGMA, radius=4)
    f = refine(views, UV, PROJ, start, LocateSettings())
    valid = np.asarray(f.valid)
    assert valid[:5].all() and not valid[5], valid
    assert np.all(np.abs(np.asarray(f.xyz)[:5] - XYZ[:5]) <= np.array([2e-5, 2e-5, 5e-4]))


def test_colour_groups_never_pair_overlapping_particles(rng):
    st = rng.uniform(0, 30, (40, 1, 2)) + rng.uniform(-1, 1, (1, 9, 2))  # 40 particles, 9 views
    order = rng.permutation(40)
    groups = colour_groups(st, order, 4.0)
    members = groups[groups < 40]
    np.testing.assert_array_equal(np.sort(members), np.arange(40))  # each particle once
    near = np.abs(st[:, None] - st[None]).max(-1).min(-1) <= 4.0  # overlap in some view
    for g in groups:
        m = g[g < 40]
        assert not np.any(near[np.ix_(m, m)] & ~np.eye(len(m), dtype=bool))
    assert groups.shape[0] % 8 == 0 and groups.shape[1] % 8 == 0
    first = [g[g < 40][0] for g in groups if np.any(g < 40)]
    assert first[0] == order[0]  # the brightest is fitted first


def test_float_settings_do_not_recompile(refine):
    """New float values (σ start, support, light floor, sweeps) reuse the compiled fit (the
    module's guard raises on a retrace), and reach it."""
    a = refine(VIEWS, UV, PROJ, START, LocateSettings(sweeps=1, sigma_px=0.6))
    b = refine(VIEWS, UV, PROJ, START, LocateSettings(sweeps=2, sigma_px=0.9, support=0.9))
    assert not np.allclose(np.asarray(a.xyz), np.asarray(b.xyz))
    assert np.asarray(b.support).min() < np.asarray(a.support).min()  # support 0.9 is stricter


@pytest.mark.parametrize("area", [False, True])
def test_residual_gradient_matches_finite_differences(area):
    """The fit's residual (scaled position, intensity, σ → patch residual) differentiated by
    JAX against central differences, in float64, for both pixel models."""
    with jax.enable_x64(True):
        p = jnp.asarray(XYZ[4], jnp.float64)
        st = jax.jit(lambda q: project_views(PROJ, UV, q, 1))(p)
        pix = patch_pixels(st, 3)
        mask = jnp.ones(pix.shape[:2])
        data = jnp.asarray(np.asarray(VIEWS))[jnp.arange(25)[:, None], pix[..., 1], pix[..., 0]]
        scale = jax.jit(lambda q: fit_mod._scales(PROJ, UV, q, 1, 2.0, 0.7))(p)
        q = jnp.concatenate([p, jnp.asarray([2.0, 0.7])])
        fn = fit_mod._residual_fn(PROJ, UV, 1, pix, mask, data, q, scale, area)
        y = jnp.asarray([0.2, -0.3, 0.4, 0.1, -0.1], jnp.float64)
        jac = np.asarray(jax.jit(jax.jacfwd(fn))(y, None))
        h = 1e-5
        f = jax.jit(jax.vmap(fn, (0, None)))
        e = h * jnp.eye(5, dtype=jnp.float64)
        fd = np.asarray((f(y[None, :] + e, None) - f(y[None, :] - e, None)) / (2 * h)).T
    assert np.abs(jac).max(axis=0).min() > 0.05  # every parameter moves the residual
    # central differences in float64 (the camera's float32 constants are exact in float64):
    # truncation O(h²) ≈ 1e-10, rounding 1e-16 / h ≈ 1e-11
    np.testing.assert_allclose(jac, fd, atol=1e-6 * np.abs(jac).max())


def test_locate_from_volume_maxima(refine):
    """Detection in a volume of compact blobs (0.1 mm voxels) seeds the fit, which then
    recovers the positions the voxel grid cannot (``refine`` guards the shared trace)."""
    grid = VolumeGrid.from_bounds((-2.4, 2.4, -1.2, 1.2, -3.2, 3.2), 0.1)
    volume = particle_volume(grid, jnp.asarray(XYZ), jnp.asarray(INTENSITY))
    f = locate_particles(VIEWS, UV, PROJ, LocateSettings(), volume=volume, grid=grid)
    assert len(f) == 6 and np.all(np.asarray(f.valid))
    got = np.asarray(f.xyz)
    match = np.argmin(np.linalg.norm(got[:, None] - XYZ[None], axis=-1), axis=1)
    np.testing.assert_array_equal(np.sort(match), np.arange(6))
    assert np.all(np.abs(got - XYZ[match]) <= np.array([2e-5, 2e-5, 5e-4]))
    with pytest.raises(ValueError, match="either"):
        locate_particles(VIEWS, UV, PROJ, LocateSettings())
    with pytest.raises(ValueError, match="grid"):
        locate_particles(VIEWS, UV, PROJ, LocateSettings(), volume=volume)


def test_bad_inputs():
    s = LocateSettings()
    with pytest.raises(ValueError, match="views"):
        refine_particles(VIEWS[0], UV, PROJ, START, s)
    with pytest.raises(ValueError, match="uv"):
        refine_particles(VIEWS, UV[:3], PROJ, START, s)
    with pytest.raises(ValueError, match="xyz0"):
        refine_particles(VIEWS, UV, PROJ, START[:, :2], s)
    with pytest.raises(ValueError, match="NaN"):
        refine_particles(VIEWS, UV, PROJ, START * np.nan, s)
    with pytest.raises(ValueError, match="intensity0"):
        refine_particles(VIEWS, UV, PROJ, START, s, intensity0=np.ones(2))
    with pytest.raises(ValueError, match="sigma_px"):
        LocateSettings(sigma_px=0.0)
    with pytest.raises(ValueError, match="radius"):
        LocateSettings(radius=0)
    empty = refine_particles(VIEWS, UV, PROJ, np.zeros((0, 3)), s)
    assert len(empty) == 0 and empty.covariance.shape == (0, 3, 3)
