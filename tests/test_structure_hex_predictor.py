"""The final disparity pass moves each window of the view by its own affine predictor
(``measure_disparities(predictor="affine")``, the default of ``reconstruct`` on half-pitch
hexagonal views): a neighbour's wrong predictor no longer deforms a window (RESULTS.md,
"Hexagonal surfaces, fifth pass"). Pinned on views made analytically (a texture of Gaussian
blobs and its exact affine warp), against the true disparity at each window's located point."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from _helpers import final_pass
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax.correlate import window_grid
from lffsi_jax.structure import BundleConfig, measure_disparities
from lffsi_jax.structure._bundle import final_predictor
from lffsi_jax.structure._disparity import window_information

SHAPE = (40, 112)  # the hexagonal Fig. 4 views (rows, cols)
GRID = window_grid(SHAPE, (16, 32), (8, 24))  # its final pass: 4 × 11 windows


def _texture(seed=0, n=160):
    """f(row, col): Gaussian blobs of σ 1.5–3 px (speckle-like, band-limited)."""
    rng = np.random.default_rng(seed)
    c = rng.uniform([-4.0, -8.0], [SHAPE[0] + 4.0, SHAPE[1] + 8.0], (n, 2))
    s, a = rng.uniform(1.5, 3.0, n), rng.uniform(0.5, 1.0, n)

    def f(r, q):
        d2 = (r[..., None] - c[:, 0]) ** 2 + (q[..., None] - c[:, 1]) ** 2
        return np.sum(a * np.exp(-d2 / (2.0 * s**2)), -1)

    return f


def _pair(d0, g, seed=0):
    """Reference and view with view(x + d(x)) = ref(x), d(x) = d0 + g·x (px, (row, col))."""
    f = _texture(seed)
    r, q = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]].astype(np.float64)
    y = np.stack([r, q], -1).reshape(-1, 2)
    x = np.linalg.solve(np.eye(2) + g, (y - d0).T).T.reshape(*SHAPE, 2)
    return f(r, q).astype(np.float32), f(x[..., 0], x[..., 1]).astype(np.float32)


def _pass(predictor):
    """The final pass of ``measure_disparities``' defaults on ``GRID``, jitted once per mode."""
    return final_pass(SHAPE, (16, 32), (8, 24), predictor)


def _errors(d0, g, predictor, outliers=True, seed=0):
    """|measured − true| (px) of the final pass at every valid window, (R, C) (NaN invalid)."""
    ref, view = _pair(d0, g, seed)
    disp = d0 + GRID.positions() @ g.T  # the true predictor at the window centres
    if outliers:  # two windows whose earlier passes lost the peak
        disp[1, 5, 1] += 2.0
        disp[2, 7, 0] -= 1.2
    at, _ = window_information(jnp.asarray(ref), GRID, "blackman")
    d, _, _, ok = _pass(predictor)(
        jnp.asarray(ref), jnp.asarray(view), jnp.asarray(disp, jnp.float32), at=at
    )
    true = d0 + np.asarray(at, np.float64) @ g.T
    e = np.linalg.norm(np.asarray(d, np.float64) - true, axis=-1)
    return np.where(np.asarray(ok), e, np.nan)


@pytest.mark.parametrize(
    "g", [np.zeros((2, 2)), np.array([[0.02, 0.0], [0.03, 0.05]])], ids=["flat", "tilted"]
)
def test_affine_predictor_ignores_wrong_neighbours(g):
    d0 = np.array([0.4, 4.3])  # an outer hexagonal view at +10 mm: ~5 px along s
    new = _errors(d0, g, "affine")
    old = _errors(d0, g, "field")
    near = (slice(0, 4), slice(4, 9))  # the windows around the two wrong predictors
    print(
        f"affine: median {np.nanmedian(new):.4f}, near {np.nanmax(new[near]):.3f} px; "
        f"field: {np.nanmedian(old):.4f}, {np.nanmax(old[near]):.3f} px"
    )
    assert np.isfinite(new).sum() >= 40  # of 44 windows
    # measured (px), flat / tilted: affine median 0.0011 / 0.0010, near the outliers max
    # 0.042 / 0.032; field 0.0088 / 0.0118 and 0.48 / 0.49. Bars between them.
    assert np.nanmedian(new) < 0.004
    assert np.nanmax(new[near]) < 0.15
    assert np.nanmedian(old) > 0.006 and np.nanmax(old[near]) > 0.3  # the old pass fails both


@settings(max_examples=6, deadline=None)
@given(
    d0=st.tuples(st.floats(-1.5, 1.5), st.floats(-5.0, 5.0)),
    g=st.tuples(*[st.floats(-0.04, 0.04)] * 4),
    seed=st.sampled_from([0, 1]),
)
def test_affine_predictor_recovers_affine_disparity(d0, g, seed):
    """No outliers: any shift and gradient of a tilted plate's range is measured at the
    located point (the true predictor: the pass must not move away from it)."""
    e = _errors(np.asarray(d0), np.asarray(g).reshape(2, 2), "affine", outliers=False, seed=seed)
    assert np.isfinite(e).sum() >= 36
    # a window's own match, no deformation error: peak-fit error only (flat: ~0.001 px);
    # gradients up to 0.04 widen the peak (0.04 × 32 px = 1.3 px across a window)
    assert np.nanmedian(e) < 0.01


def test_default_by_lattice_and_bad_value():
    assert final_predictor(BundleConfig(resample_s=2)) == "affine"  # half-pitch hexagonal
    assert final_predictor(BundleConfig()) == "affine"  # rectangular too ("Rect 0° plates")
    assert final_predictor(BundleConfig(resample_s=2, final_predictor="field")) == "field"
    ref = jnp.zeros(SHAPE)
    with pytest.raises(ValueError, match="predictor must be 'field' or 'affine'"):
        measure_disparities(ref, ref[None], windows=(16,), overlaps=(8,), predictor="window")
