"""Coverage of the per-particle 1σ under model mismatch (issue 16, COVER): particles fitted
among particles the fit does not know (light the scene lacks, as the ring's unfound ones) —
the view-clustered covariance alone covers far less than 68 % of the errors; scaled by the
fit's reduced χ² (``_covariance.chi2_scale``, against ``noise_level``) it covers about twice
as many (z ≈ 68 %, x, y ≈ 47 %: short of the goal laterally). Under pure noise the scale
stays ≈ 1 (``tests/test_track_fit.py``).
A blur σ off by 20 % is no mismatch here: the fit fits each particle's σ."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from _helpers import TRACK_CAM, TRACK_INTENSITY, TRACK_UV, TRACK_XYZ

from lffsi_jax.flow import RayProjector, particle_views
from lffsi_jax.track import LocateSettings, refine_particles
from lffsi_jax.track import _fit as fit_mod
from lffsi_jax.track._covariance import chi2_scale, noise_level

CAM, UV, XYZ, INTENSITY = TRACK_CAM, TRACK_UV, TRACK_XYZ, TRACK_INTENSITY
PROJ = RayProjector(CAM)
DRAWS, UNFOUND = 10, 12


def _draws(settings):
    """(errors, 1σ) ``(≤ DRAWS·6, 3)`` mm of the valid fits of ``DRAWS`` noisy frames, each
    with ``UNFOUND`` particles not in the fit (uniform over ±2 × ±2 × ±3 mm, 0.3–1 × 2 of
    light: as bright as the fitted ones) whose light the scene lacks."""
    rng = np.random.default_rng(7)
    err, sig = [], []
    for _ in range(DRAWS):
        xyz = XYZ + rng.normal(0, [0.03, 0.03, 0.3], (6, 3)).astype(np.float32)
        near = rng.uniform([-2, -2, -3], [2, 2, 3], (UNFOUND, 3)).astype(np.float32)
        light = 2.0 * rng.uniform(0.3, 1.0, UNFOUND).astype(np.float32)
        v = particle_views(
            PROJ,
            UV,
            (32, 32),
            np.concatenate([xyz, near]),
            np.concatenate([INTENSITY, light]),
            sigma_px=0.8,
            radius=4,
        )
        v = v + 0.01 * float(jnp.max(v)) * rng.normal(size=v.shape).astype(np.float32)
        start = xyz + rng.normal(0, [0.02, 0.02, 0.2], (6, 3)).astype(np.float32)
        f = refine_particles(v, UV, PROJ, start, settings)
        ok = np.asarray(f.valid)
        err.append((np.asarray(f.xyz) - xyz)[ok])
        sig.append(np.sqrt(np.diagonal(np.asarray(f.covariance), axis1=1, axis2=2))[ok])
    return np.concatenate(err), np.concatenate(sig)


def test_chi2_scaled_sigma_covers_model_mismatch(monkeypatch):
    # distinct static ``iterations`` give each road its own trace (the patch is read at trace)
    e, s = _draws(LocateSettings(iterations=22))
    with monkeypatch.context() as m:
        m.setattr(fit_mod, "chi2_scale", lambda rss, dof, noise: 1.0)
        e0, s0 = _draws(LocateSettings(iterations=21))
    cover, old = np.abs(e) <= s, np.abs(e0) <= s0
    print("coverage x y z: scaled", cover.mean(0), "unscaled", old.mean(0), "n", len(e))
    assert len(e) >= 0.75 * 6 * DRAWS and len(e0) >= 0.75 * 6 * DRAWS
    # measured (seed 7, 57 fits): scaled 46 / 47 / 67 % (pooled 53 %), unscaled 21 / 23 / 23 %
    # (22 %); with 8 draws of another seed 51 / 60 / 79 against 28 / 43 / 40 %. The goal 68 ± 10
    # is NOT met laterally (the χ² scale is isotropic; the unknown light biases x, y more):
    # asserted is the move toward it, ≥ 4 binomial SE (pooled ≥ 135 errors, SE ≤ 4.3 %)
    assert old.mean() < 0.40, old.mean(0)  # the old 1σ: a third or less
    assert cover.mean() > old.mean() + 0.20, (cover.mean(0), old.mean(0))
    assert 0.45 <= cover.mean() <= 0.90, cover.mean(0)
    assert np.all(cover.mean(0) > old.mean(0) + 0.10)


def test_chi2_scale_and_noise_level():
    """max(χ²_ν, 1) of a known residual sum; the robust σ of noise with 10 % outliers."""
    assert float(chi2_scale(400.0, 100.0, 0.5)) == pytest.approx(16.0)
    assert float(chi2_scale(10.0, 100.0, 0.5)) == 1.0  # below 1: pixel noise, no shrinking
    rng = np.random.default_rng(3)
    r = rng.normal(0, 0.02, (5, 40, 40))
    r[:, :4] += 5.0  # particles' leftover light on 10 % of the pixels
    # 10 % contamination moves the median and MAD: measured 0.0233 (+16 %), a std 0.6 (30×)
    assert float(noise_level(jnp.asarray(r, jnp.float32))) == pytest.approx(0.02, rel=0.25)
    assert float(jnp.std(jnp.asarray(r))) > 10 * 0.02  # a plain std would not do
