"""View sampling under sensor and lenslet defects: a per-pixel gain pattern (PRNU) is flat-fielded
away, bad pixels are left out, and unlit lenslets are filled from their neighbours."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from lffsi_jax import lightfield as lf
from lffsi_jax import optics, synth
from lffsi_jax.lightfield._fill import fill_lenslets
from lffsi_jax.lightfield._flat import bad_pixels
from lffsi_jax.lightfield._sample import median3x3

UV = jnp.array([[u, v] for v in (-3.0, 0.0, 2.5) for u in (-2.0, 0.0, 3.0)])


@functools.cache
def _scene():
    """White and a speckled plate at −8 mm on an 8 × 7 lenslet crop, grid; (H, W) counts."""
    cam = optics.crop(optics.imperx_b6620("rectangular"), 8, 7)
    white = 3000.0 * optics.render_surface(cam, synth.Plate(0.0, synth.UniformTexture()),
                                           jax.random.key(0), samples_per_pixel=2)
    p = float(cam.object_pitch)
    tex = synth.SpeckleTexture(1.5 * p, 3 * p, fill=0.8, background=0.2, edge=0.2 * p, seed=1)
    raw = 3000.0 * optics.render_surface(cam, synth.Plate(-8.0, tex), jax.random.key(1),
                                         samples_per_pixel=2)
    return np.asarray(white), np.asarray(raw), lf.fit_grid(np.asarray(white))


def _ratio_of_sums(raw, white, grid):
    """The previous devignetting: sampled frame / sampled white (kernel-weighted sums)."""
    a = lf.perspective_views(raw, grid, UV, kernel="gaussian")[0]
    b = lf.perspective_views(white, grid, UV, kernel="gaussian")[0]
    return np.asarray(a / b * jnp.mean(b))


def test_pixel_gain_pattern_is_flat_fielded(rng):
    """Frame and white × the same 3 % per-pixel gain: the views match the pattern-free views to
    0.3 % of the view std (measured 0.12 %; the white's median shape still carries ~0.4 · 3 % of
    the gain), where the ratio of sampled sums is off by more than twice that."""
    white, raw, grid = _scene()
    gain = 1.0 + 0.03 * rng.standard_normal(white.shape).astype(np.float32)
    kw = {"kernel": "gaussian"}
    clean = np.asarray(lf.perspective_views(raw, grid, UV, white=white, **kw)[0])
    pat = np.asarray(lf.perspective_views(raw * gain, grid, UV, white=white * gain, **kw)[0])
    scale = np.std(clean)
    new = np.std(pat - clean) / scale
    old = np.std(_ratio_of_sums(raw * gain, white * gain, grid) - _ratio_of_sums(raw, white, grid)) / scale
    print(f"relative view error: per-pixel {new:.4f}, ratio of sums {old:.4f}")
    assert new < 0.003 and old > 2 * new


def test_bad_pixels_found_and_left_out(rng):
    """Pixels of lit microimages that read 0 or stuck high in the white (and the frame) are
    flagged; the views keep within 1 % of the clean views (a stuck pixel averaged in would
    move a sample by > 20 %)."""
    white, raw, grid = _scene()
    lit = median3x3(jnp.asarray(white)) > 0.5 * white.max()
    idx = rng.choice(np.flatnonzero(np.asarray(lit)), 60, replace=False)
    dead, hot = idx[:30], idx[30:]
    w, r = white.copy().reshape(-1), raw.copy().reshape(-1)
    w[dead] = r[dead] = 0.0
    w[hot] = r[hot] = 4 * white.max()
    w, r = w.reshape(white.shape), r.reshape(white.shape)
    found = np.asarray(bad_pixels(jnp.asarray(w))).reshape(-1)
    assert found[idx].all()
    assert found[np.asarray(lit).reshape(-1)].sum() == len(idx)  # no false alarm inside the disks
    kw = {"kernel": "gaussian"}
    clean = np.asarray(lf.perspective_views(raw, grid, UV, white=white, **kw)[0])
    bad = np.asarray(lf.perspective_views(r, grid, UV, white=w, **kw)[0])
    assert np.max(np.abs(bad - clean)) / np.max(clean) < 0.01


def test_missing_lenslet_is_filled():
    """A lenslet dark in the white and the frame (missing) gets the mean of its neighbours in
    every view instead of 0: within 20 % of the clean sample (the speckle's contrast), and
    lenslets away from it unchanged."""
    white, raw, grid = _scene()
    c = np.asarray(grid.centers)[4, 5]
    yy, xx = np.mgrid[:white.shape[0], :white.shape[1]]
    hole = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 < (0.5 * float(grid.pitch_px)) ** 2
    w, r = np.where(hole, 0.0, white), np.where(hole, 0.0, raw)
    clean = np.asarray(lf.perspective_views(raw, grid, UV, white=white)[0])
    out = np.asarray(lf.perspective_views(r, grid, UV, white=w)[0])
    ref = np.asarray(fill_lenslets(jnp.asarray(clean), jnp.zeros(clean.shape, bool).at[:, 4, 5].set(True)))
    np.testing.assert_allclose(out[:, 4, 5], ref[:, 4, 5], rtol=0.02)
    assert np.all(np.abs(out[:, 4, 5] - clean[:, 4, 5]) < 0.2 * clean.max())
    far = np.ones(clean.shape[1:], bool)
    far[3:6, 4:7] = False
    np.testing.assert_allclose(out[:, far], clean[:, far], rtol=1e-5)


@given(a=st.floats(-2, 2), b=st.floats(-2, 2), shape=st.sampled_from([(5, 7), (6, 6)]),
       seed=st.integers(0, 99))
def test_fill_is_exact_on_a_linear_ramp(a, b, shape, seed):
    """Isolated bad samples of a linear field a·t + b·s are filled exactly (mean of the
    symmetric 3×3 ring of a plane); good samples are untouched."""
    n_t, n_s = shape
    t, s = np.mgrid[:n_t, :n_s]
    v = (a * t + b * s + 10.0)[None].astype(np.float32)
    bad = np.zeros((1, n_t, n_s), bool)
    pick = np.random.default_rng(seed).choice((n_t - 2) * (n_s - 2), 2, replace=False)
    bad[0, 1 + pick // (n_s - 2), 1 + pick % (n_s - 2)] = True
    if np.abs(np.diff(np.argwhere(bad[0]), axis=0)).max() <= 1:
        bad[0, 1 + pick[1] // (n_s - 2), 1 + pick[1] % (n_s - 2)] = False  # keep them isolated
    out = np.asarray(fill_lenslets(jnp.asarray(np.where(bad, -99.0, v)), jnp.asarray(bad)))
    np.testing.assert_allclose(out, v, atol=1e-4)
