"""Coverage of the per-particle 1σ under model mismatch (issue 16, COVER, COVER2): particles
fitted among particles the fit does not know (light the scene lacks, as the ring's unfound
ones), each kind's covariance at the same fits (``_refit.refit_covariance``). The view-clustered
sandwich alone covers about a fifth of the errors; scaled by the fit's reduced χ² (``"views"``,
the default) about half, short laterally; the unmodelled-particle kind (``"neighbours"``:
their light coherent across the views) about 68 %. Under pure noise every kind covers 68 %
(``tests/test_track_covariance.py``, ``tests/test_track_fit.py``).
A blur σ off by 20 % is no mismatch here: the fit fits each particle's σ."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from _helpers import TRACK_CAM, TRACK_INTENSITY, TRACK_UV, TRACK_XYZ

from lffsi_jax.flow import RayProjector, particle_views
from lffsi_jax.track import LocateSettings, refine_particles
from lffsi_jax.track._covariance import chi2_scale, noise_level
from lffsi_jax.track._refit import refit_covariance

CAM, UV, XYZ, INTENSITY = TRACK_CAM, TRACK_UV, TRACK_XYZ, TRACK_INTENSITY
PROJ = RayProjector(CAM)
DRAWS, UNFOUND = 10, 12
KINDS = ("views", "sandwich", "neighbours")


def _draws():
    """Errors ``(≤ DRAWS·6, 3)`` mm of the valid fits of ``DRAWS`` noisy frames, each with
    ``UNFOUND`` particles not in the fit (uniform over ±2 × ±2 × ±3 mm, 0.3–1 × 2 of light: as
    bright as the fitted ones) whose light the scene lacks, and each kind's 1σ there."""
    rng = np.random.default_rng(7)
    err, sig = [], {k: [] for k in KINDS}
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
        f = refine_particles(v, UV, PROJ, start, LocateSettings())
        ok = np.asarray(f.valid)
        err.append((np.asarray(f.xyz) - xyz)[ok])
        for k in KINDS:
            c = f.covariance if k == "views" else refit_covariance(
                v, UV, PROJ, start, f, LocateSettings(covariance=k)
            )  # fmt: skip
            sig[k].append(np.sqrt(np.diagonal(np.asarray(c), axis1=1, axis2=2))[ok])
    return np.concatenate(err), {k: np.concatenate(s) for k, s in sig.items()}


def test_neighbour_kind_covers_unfound_particles():
    e, sig = _draws()
    cover = {k: np.mean(np.abs(e) <= s, axis=0) for k, s in sig.items()}
    print("coverage x y z", {k: np.round(v, 3) for k, v in cover.items()}, "n", len(e))
    assert len(e) >= 0.75 * 6 * DRAWS
    # measured (seed 7, 57 fits): neighbours 74 / 60 / 74 % (pooled 69 %), views (CR1 × χ²)
    # 46 / 47 / 67 % (53 %), sandwich 21 / 23 / 23 % (22 %). Pooled: ≥ 135 errors, binomial SE
    # ≤ 4.3 %: the band 68 ± 10 is > 2 SE either side
    assert abs(cover["neighbours"].mean() - 0.68) < 0.10, cover["neighbours"]
    assert np.all(cover["neighbours"] > 0.50), cover["neighbours"]
    assert not abs(cover["views"].mean() - 0.68) < 0.10, cover["views"]  # short laterally
    assert cover["sandwich"].mean() < 0.40, cover["sandwich"]
    assert cover["views"].mean() > cover["sandwich"].mean() + 0.20  # the χ² scale helps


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
