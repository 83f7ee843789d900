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
    """White and a speckled plate at −8 mm on an 8 × 7 lenslet crop ((H, W) counts), and the
    grid of the camera's true microimage centres."""
    cam = optics.crop(optics.imperx_b6620("rectangular"), 8, 7)
    white = 3000.0 * optics.render_surface(
        cam, synth.Plate(0.0, synth.UniformTexture()), jax.random.key(0), samples_per_pixel=16
    )
    p = float(cam.object_pitch)
    tex = synth.SpeckleTexture(1.5 * p, 3 * p, fill=0.8, background=0.2, edge=0.2 * p, seed=1)
    raw = 3000.0 * optics.render_surface(
        cam, synth.Plate(-8.0, tex), jax.random.key(1), samples_per_pixel=2
    )
    c = np.asarray(cam.microimage_centers(), np.float32)  # the true centres: (n_t, n_s, 2) px
    pitch = float(np.linalg.norm(c[0, 1] - c[0, 0]))
    grid = lf.LensletGrid(
        "rectangular", white.shape, c[0, 0], [[pitch, 0.0], [0.0, pitch]], centers=c
    )
    return np.asarray(white), np.asarray(raw), grid


def _inner(grid):
    """Lenslets one away from the crop's border (whole, lit microimages)."""
    ok = np.zeros((grid.n_t, grid.n_s), bool)
    ok[1:-1, 1:-1] = True
    return ok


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
    ok = _inner(grid)
    scale = np.std(clean[:, ok])
    new = np.std((pat - clean)[:, ok]) / scale
    ref = _ratio_of_sums(raw * gain, white * gain, grid) - _ratio_of_sums(raw, white, grid)
    old = np.std(ref[:, ok]) / scale
    print(f"relative view error: per-pixel {new:.4f}, ratio of sums {old:.4f}")
    assert new < 0.003 and old > 2 * new


def test_bad_pixels_found_and_left_out(rng):
    """Pixels of lit microimages that read 0 or stuck high in the white (and the frame) are
    flagged; the views of whole microimages keep within 6 % of the clean views' maximum."""
    white, raw, grid = _scene()
    lit = median3x3(jnp.asarray(white)) > 0.5 * white.max()
    idx = rng.choice(np.flatnonzero(np.asarray(lit)), 60, replace=False)
    dead, hot = idx[:30], idx[30:]
    w, r = white.copy().reshape(-1), raw.copy().reshape(-1)
    w[dead] = r[dead] = 0.0
    w[hot] = r[hot] = 4 * white.max()
    w, r = w.reshape(white.shape), r.reshape(white.shape)
    found = np.asarray(bad_pixels(jnp.asarray(w))).reshape(-1)
    assert found[idx].all(), np.argwhere(~found[idx])
    n_lit = int(np.asarray(lit).sum())  # render noise of the white: ~0.2 % false alarms (measured)
    assert found[np.asarray(lit).reshape(-1)].sum() <= len(idx) + 0.005 * n_lit
    kw = {"kernel": "gaussian"}
    clean = np.asarray(lf.perspective_views(raw, grid, UV, white=white, **kw)[0])
    bad = np.asarray(lf.perspective_views(r, grid, UV, white=w, **kw)[0])
    ok = _inner(grid)
    err = np.max(np.abs(bad - clean)[:, ok]) / np.max(clean)
    print(f"bad pixels: largest view change {err:.4f} of the view maximum")
    # measured 0.03 (the good neighbours interpolate the speckled microimage); the stuck pixel
    # averaged in (centre-tap weight ~0.3 at 4× the white) would move a sample by ~100 %
    assert err < 0.06


def test_missing_lenslet_is_filled():
    """A lenslet dark in the white and the frame (missing) gets the mean of its neighbours in
    every view instead of 0 (within the range of its neighbours: no outlier), and lenslets
    away from it unchanged."""
    white, raw, grid = _scene()
    c = np.asarray(grid.centers)[3, 4]
    yy, xx = np.mgrid[: white.shape[0], : white.shape[1]]
    hole = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 < (0.5 * float(grid.pitch_px)) ** 2
    w, r = np.where(hole, 0.0, white), np.where(hole, 0.0, raw)
    clean = np.asarray(lf.perspective_views(raw, grid, UV, white=white)[0])
    out = np.asarray(lf.perspective_views(r, grid, UV, white=w)[0])
    ref = np.asarray(
        fill_lenslets(jnp.asarray(clean), jnp.zeros(clean.shape, bool).at[:, 3, 4].set(True))
    )
    np.testing.assert_allclose(out[:, 3, 4], ref[:, 3, 4], rtol=0.02)
    ring = clean[:, 2:5, 3:6].reshape(len(UV), 9)[:, [0, 1, 2, 3, 5, 6, 7, 8]]
    assert np.all((out[:, 3, 4] >= ring.min(1)) & (out[:, 3, 4] <= ring.max(1)))  # no outlier
    far = np.ones(clean.shape[1:], bool)
    far[2:5, 3:6] = False
    # the white's mean lit level (the output's unit) drops ~0.1 % without the lenslet
    np.testing.assert_allclose(out[:, far], clean[:, far], rtol=3e-3)


@given(
    a=st.floats(-2, 2),
    b=st.floats(-2, 2),
    shape=st.sampled_from([(5, 7), (6, 6)]),
    seed=st.integers(0, 99),
)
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
    out = np.asarray(jax.jit(fill_lenslets)(jnp.asarray(np.where(bad, -99.0, v)), jnp.asarray(bad)))
    np.testing.assert_allclose(out, v, atol=1e-4)


@given(
    line=st.sampled_from([(0, 1), (1, 0), (1, 1), (1, -1)]),
    level=st.floats(0, 100),
    step=st.floats(50, 1000),
    seed=st.integers(0, 99),
)
def test_fill_follows_an_edge(line, level, step, seed):
    """A bad sample on a straight edge (a speckle's rim at lenslet scale) along a row, a column
    or a diagonal is filled from its own side: within 1 % of the step. The 3×3 mean the fill
    replaced mixes both sides (3/8 to 5/8 of the step off)."""
    n_t, n_s = 7, 8
    t, s = np.mgrid[:n_t, :n_s]
    rng = np.random.default_rng(seed)
    t0, s0 = int(rng.integers(2, n_t - 2)), int(rng.integers(2, n_s - 2))
    dt, ds = line
    side = ds * (t - t0) - dt * (s - s0)  # 0 on the edge's line through (t0, s0)
    v = np.where(side >= 0, level + step, level)[None].astype(np.float32)
    bad = np.zeros((1, n_t, n_s), bool)
    bad[0, t0, s0] = True
    out = np.asarray(jax.jit(fill_lenslets)(jnp.asarray(np.where(bad, 0.0, v)), jnp.asarray(bad)))
    assert abs(out[0, t0, s0] - v[0, t0, s0]) < 0.01 * step
    np.testing.assert_array_equal(out[~bad], v[~bad])
