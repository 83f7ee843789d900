"""Float settings (and the ``unbias`` switch) of the surface reconstruction are traced:
``reconstruct`` and ``reconstruct_frame`` with other thresholds, or with the window-overlap
correction off, reuse their compilation (one trace)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from lffsi_jax.calib import Calibration, fit_dlfc, view_grid
from lffsi_jax.lightfield import LensletGrid
from lffsi_jax.optics import crop, imperx_b6620, project
from lffsi_jax.structure import _bundle, reconstruct, reconstruct_frame, surface_settings

_FLOATS = dict(
    snr_threshold=3.0,
    ransac_threshold=0.3,
    min_inlier_fraction=0.4,
    focal_resolution=0.4,
    min_texture=0.05,
    outlier_threshold=1.5,
    outlier_eps=0.03,
    aspect=0.9,
)


def _calibration():
    """A cubic DLFC (no depth terms) of the 40×32-lenslet crop with 13 views (|uv| ≤ 2 px): the
    static settings and shapes of ``tests/test_pipeline_run.py``'s ``lffsi run`` surface frames,
    so the suite compiles that bundling program once (the JAX compilation cache of the run)."""
    cam = crop(imperx_b6620(), 40, 32)
    uv = view_grid(2.0)
    g = np.stack(
        np.meshgrid(
            np.linspace(-2.5, 2.5, 4),
            np.linspace(-2.0, 2.0, 4),
            np.linspace(-10, 10, 6),
            indexing="ij",
        ),
        -1,
    ).reshape(-1, 3)
    xyz, uvs = np.repeat(g, len(uv), 0), np.tile(uv, (len(g), 1))
    st = np.asarray(
        jax.vmap(lambda p, q: project(cam, p, q))(
            jnp.asarray(xyz, jnp.float32), jnp.asarray(uvs, jnp.float32)
        )
    )
    model, _ = fit_dlfc(xyz, uvs, st, order=3)
    c = np.asarray(cam.microimage_centers(), np.float64)
    grid = LensletGrid(
        "rectangular",
        (cam.height_px, cam.width_px),
        c[0, 0],
        np.stack([c[0, 1] - c[0, 0], c[1, 0] - c[0, 0]]),
        c,
    )
    return Calibration(grid, model, {"views": uv}, "", {})


def test_other_float_settings_do_not_retrace(monkeypatch, rng):
    cal = _calibration()
    counted = eqx.debug.assert_max_traces(_bundle.bundle_points, max_traces=1)
    monkeypatch.setattr(_bundle, "bundle_points", counted)  # runs once per trace of _reconstruct
    raw = rng.poisson(200.0, cal.grid.image_shape).astype(np.float32)
    a = surface_settings(cal)
    b = surface_settings(cal, **_FLOATS, unbias=False)
    key = jax.random.key(0)
    pa = reconstruct_frame(raw, cal, a, key)
    pb = reconstruct_frame(raw, cal, b, key)  # a retrace would raise in assert_max_traces
    views = jnp.asarray(rng.normal(size=(len(a.uv), cal.grid.n_t, cal.grid.n_s)), jnp.float32)
    cfg = eqx.tree_at(lambda c: c.snr_threshold, b.bundle, jnp.asarray(2.5, jnp.float32))
    reconstruct(views, jnp.asarray(a.uv, jnp.float32), cal.dlfc, key, cfg)
    assert pa.xyz.shape == pb.xyz.shape
    for name, value in _FLOATS.items():  # stored as float32 arrays, with the given value
        leaf = getattr(b.bundle, name)
        assert isinstance(leaf, jax.Array) and leaf.dtype == jnp.float32
        assert abs(float(leaf) - value) < 1e-6
    for bundle, on in ((a.bundle, True), (b.bundle, False)):  # a bool array leaf
        assert isinstance(bundle.unbias, jax.Array) and bundle.unbias.dtype == jnp.bool_
        assert bool(bundle.unbias) is on
