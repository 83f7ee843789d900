"""Coverage of the per-particle 1σ under model mismatch (issue 16, COVER): particles fitted
with faint unmodelled neighbours (light the scene lacks, as the ring's unfound particles) —
the view-clustered covariance alone covers far less than 68 % of the errors; scaled by the
fit's reduced χ² (``_covariance.chi2_scale``, against ``noise_level``) it covers 68 ± 10 %.
Under pure noise the scale stays ≈ 1 (``tests/test_track_fit.py``)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from lffsi_jax.flow import RayProjector, particle_views
from lffsi_jax.optics import crop, imperx_b6620
from lffsi_jax.track import LocateSettings, refine_particles
from lffsi_jax.track import _fit as fit_mod
from lffsi_jax.track._covariance import chi2_scale, noise_level

CAM = crop(imperx_b6620(), 32, 32)
PROJ = RayProjector(CAM)
U = np.arange(-4.0, 5.0, 2.0, dtype=np.float32)
UV = np.stack(np.meshgrid(U, U, indexing="xy"), -1).reshape(-1, 2)  # 25 views
XYZ = np.array(
    [
        [-1.213, -0.587, -2.468],
        [0.041, -0.622, 1.037],
        [1.187, -0.574, 2.812],
        [-1.226, 0.618, 0.429],
        [0.033, 0.652, -1.276],
        [1.219, 0.583, -0.161],
    ],
    np.float32,
)
INTENSITY = np.array([2.0, 1.5, 2.5, 1.8, 2.2, 3.0], np.float32)
DRAWS = int(__import__("os").environ.get("DRAWS", 16))
LO, HI = (float(x) for x in __import__("os").environ.get("RANGE", "1 2").split())


def _draws(settings):
    """(errors, 1σ) ``(DRAWS·6, 3)`` mm of the fits of ``DRAWS`` noisy frames, each particle
    with an unmodelled neighbour 1–2 lenslets off laterally, ±1 mm in depth, 0.3–0.5× its
    light."""
    rng = np.random.default_rng(7)
    pitch = float(CAM.object_pitch)
    err, sig = [], []
    for _ in range(DRAWS):
        xyz = XYZ + rng.normal(0, [0.03, 0.03, 0.3], (6, 3)).astype(np.float32)
        ang = rng.uniform(0, 2 * np.pi, 6)
        off = np.stack([np.cos(ang), np.sin(ang), np.zeros(6)], 1) * rng.uniform(LO, HI, (6, 1))
        off = off * pitch + np.stack([np.zeros(6), np.zeros(6), rng.uniform(-1, 1, 6)], 1)
        near = (xyz + off).astype(np.float32)
        light = INTENSITY * rng.uniform(0.3, 0.5, 6).astype(np.float32)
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
    cover = np.mean(np.abs(e) <= s, axis=0)
    old = np.mean(np.abs(e0) <= s0, axis=0)
    print("coverage x y z: scaled", cover, "unscaled", old, "n", len(e))
    assert len(e) >= 0.9 * 6 * DRAWS
    # 68 ± 10 %: ~90 errors per axis give a binomial SE of 5 %; the unscaled one covers less
    assert np.all(np.abs(cover - 0.68) <= 0.10), cover
    assert np.all(old < 0.58), old


def test_chi2_scale_and_noise_level():
    """max(χ²_ν, 1) of a known residual sum; the robust σ of noise with 10 % outliers."""
    assert float(chi2_scale(400.0, 100.0, 0.5)) == pytest.approx(16.0)
    assert float(chi2_scale(10.0, 100.0, 0.5)) == 1.0  # below 1: pixel noise, no shrinking
    rng = np.random.default_rng(3)
    r = rng.normal(0, 0.02, (5, 40, 40))
    r[:, :4] += 5.0  # particles' leftover light on 10 % of the pixels
    assert float(noise_level(jnp.asarray(r, jnp.float32))) == pytest.approx(0.02, rel=0.1)
    assert float(jnp.std(jnp.asarray(r))) > 10 * 0.02  # a plain std would not do
