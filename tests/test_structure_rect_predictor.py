"""The rectangular camera's final disparity pass moves each window by its own affine predictor
too (``BundleConfig.final_predictor`` None: ``"affine"`` on every lattice). On the matrix's
56×42 crop about half the plate's windows are textureless (the card between the speckles);
their PIV passes leave predictors 0.4–1.0 px off (0° plate at −8 mm), and the interpolated
predictor field carried those into the textured windows beside them: a per-window disparity
scale error, the same in every noise draw (RESULTS.md, "Rect 0° plates"). Pinned on views
made analytically (Gaussian blobs and their exact shift) on the rectangular view shape."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from _helpers import final_pass
from test_structure_hex_windows import _calibration, _camera

from lffsi_jax.correlate import window_grid
from lffsi_jax.structure import BundleConfig, surface_settings
from lffsi_jax.structure._bundle import final_predictor
from lffsi_jax.structure._disparity import window_information

SHAPE = (42, 56)  # the matrix's rectangular crop: views of 42 rows × 56 columns
GRID = window_grid(SHAPE, 16, 8)  # its final pass: 4 × 6 windows of 16 px
D0 = np.array([0.9, 1.9])  # (row, col) px: an outer view (|uv| ≈ 4.5 px) of the −8 mm plate
WRONG = {(1, 2): (0.0, 1.0), (2, 1): (-0.6, 0.0)}  # two textureless windows' lost predictors


def _pair(seed=0, n=90):
    """Reference and view of a 0° plate, view(x + D0) = ref(x): Gaussian blobs of σ 1.5–3 px."""
    rng = np.random.default_rng(seed)
    c = rng.uniform([-4.0, -4.0], [SHAPE[0] + 4.0, SHAPE[1] + 4.0], (n, 2))
    s, a = rng.uniform(1.5, 3.0, n), rng.uniform(0.5, 1.0, n)
    r, q = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]].astype(np.float64)

    def f(dr, dc):
        d2 = (r[..., None] - dr - c[:, 0]) ** 2 + (q[..., None] - dc - c[:, 1]) ** 2
        return np.sum(a * np.exp(-d2 / (2.0 * s**2)), -1).astype(np.float32)

    return f(0.0, 0.0), f(*D0)


def _pass(predictor):
    """The final pass of ``measure_disparities``' defaults on ``GRID``, jitted once per mode."""
    return final_pass(SHAPE, 16, 8, predictor)


def _errors(predictor, seed=0):
    """|measured − D0| (px) of the final pass at every valid window, (R, C) (NaN invalid), with
    the true predictor everywhere but at the two ``WRONG`` windows."""
    ref, view = _pair(seed)
    disp = np.broadcast_to(D0, (*GRID.counts, 2)).copy()
    for rc, e in WRONG.items():
        disp[rc] += e
    at, _ = window_information(jnp.asarray(ref), GRID, "blackman")
    d, _, _, ok = _pass(predictor)(
        jnp.asarray(ref), jnp.asarray(view), jnp.asarray(disp, jnp.float32), at=at
    )
    e = np.linalg.norm(np.asarray(d, np.float64) - D0, axis=-1)
    return np.where(np.asarray(ok), e, np.nan)


def test_rect_default_ignores_wrong_neighbours():
    """The default road's final pass (``final_predictor(BundleConfig())``, what ``reconstruct``
    and ``surface_settings`` give a rectangular camera) keeps the windows beside two lost
    predictors at their own disparity."""
    default = final_predictor(BundleConfig())
    near = np.zeros(GRID.counts, bool)
    near[0:4, 0:4] = True  # the textured windows around the two lost predictors
    for rc in WRONG:
        near[rc] = False  # the chain drops these (no texture)
    for seed in (0, 1):
        new, old = _errors(default, seed)[near], _errors("field", seed)[near]
        rms = lambda e: float(np.sqrt(np.nanmean(e**2)))  # noqa: E731
        print(
            f"seed {seed}: default ({default}): median {np.nanmedian(new):.4f}, rms {rms(new):.4f}"
            f" px; field: {np.nanmedian(old):.4f}, {rms(old):.4f} px"
        )
        assert np.isfinite(new).sum() >= 12  # of 14
        # measured (px), seeds 0 / 1: default (affine) median 0.001 / 0.002, rms 0.019 / 0.003;
        # field median 0.067 / 0.032, rms 0.12 / 0.065 (seed 2: 0.001, 0.006; 0.029, 0.075).
        # Bars between them.
        assert np.nanmedian(new) < 0.005 and rms(new) < 0.03
        assert np.nanmedian(old) > 0.02 and rms(old) > 0.05  # the old rectangular default fails


def test_rect_settings_take_the_affine_pass():
    rect = surface_settings(_calibration(_camera("rectangular"), 4.6)).bundle
    assert final_predictor(rect) == "affine"  # was "field" on rectangular views
    assert final_predictor(BundleConfig()) == "affine"
    assert final_predictor(BundleConfig(resample_s=2)) == "affine"
    assert final_predictor(BundleConfig(final_predictor="field")) == "field"  # still chosen
