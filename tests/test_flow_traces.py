"""No recompilation when only values change: every public jitted flow / correlate entry point is
traced once for two calls that differ in float settings (or array values), checked with
``equinox.debug.assert_max_traces`` around the jitted body the public function calls."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lffsi_jax.correlate._deform as deform
import lffsi_jax.correlate._fft as fft
import lffsi_jax.correlate._multipass as multipass
import lffsi_jax.correlate._peak as peak
import lffsi_jax.correlate._validate as validate
import lffsi_jax.correlate._windows as windows
import lffsi_jax.flow._ideal as ideal
import lffsi_jax.flow._mart as mart_mod
import lffsi_jax.flow._project as project
import lffsi_jax.flow._views as views_mod
from lffsi_jax import synth
from lffsi_jax.correlate import PIVSettings, window_grid
from lffsi_jax.flow import (
    MARTSettings,
    RayProjector,
    VolumeGrid,
    fit_geometry,
    flow_settings,
    pair_field,
    reconstruct_volume,
)
from lffsi_jax.optics import crop, imperx_b6620

CAM = crop(imperx_b6620(), 16, 16)
U = np.array([-3.0, 0.0, 3.0], np.float32)
UV = np.stack(np.meshgrid(U, U, indexing="xy"), -1).reshape(-1, 2)
GRID = VolumeGrid.from_bounds((-1.0, 1.0, -1.0, 1.0, -0.5, 0.5), 0.125)  # 16 × 16 × 8 voxels
GEOM = fit_geometry(RayProjector(CAM), GRID, UV, (16, 16))


def guard(monkeypatch, module, name):
    """Replace ``module.name`` (an ``eqx.filter_jit`` function) by the same jit of its body
    wrapped in ``assert_max_traces(max_traces=1)``; returns the guarded function."""
    body = getattr(module, name).__wrapped__
    guarded = eqx.filter_jit(eqx.debug.assert_max_traces(body, max_traces=1))
    monkeypatch.setattr(module, name, guarded)
    return guarded


@pytest.fixture(scope="module")
def volume():
    pos = jax.random.uniform(jax.random.key(3), (30, 3), minval=-0.8, maxval=0.8) * jnp.array(
        [[1, 1, 0.5]]
    )
    return ideal.particle_volume(GRID, pos), pos


def test_mart_float_settings_do_not_recompile(monkeypatch, volume):
    views = project.forward_project(GEOM, volume[0])
    guard(monkeypatch, mart_mod, "_mart")
    a = mart_mod.mart(GEOM, views, settings=MARTSettings(iterations=2, views_per_block=3))
    b = mart_mod.mart(
        GEOM,
        views,
        settings=MARTSettings(
            iterations=2, views_per_block=3, relaxation=0.5, eps=1e-5, view_blur=0.6
        ),
    )
    c = mart_mod.mart(
        GEOM, views, iterations=2, views_per_block=3, relaxation=1.2, view_blur=0.3
    )  # old style
    assert not np.allclose(
        np.asarray(a.volume), np.asarray(b.volume)
    )  # the values did reach the kernel
    assert not np.allclose(np.asarray(b.volume), np.asarray(c.volume))
    with pytest.raises(
        RuntimeError, match="traced"
    ):  # the guard has teeth: a static change retraces
        mart_mod.mart(GEOM, views, iterations=3, views_per_block=3)


def test_flow_driver_float_settings_do_not_recompile(monkeypatch, volume):
    views = np.asarray(project.forward_project(GEOM, volume[0]))
    guard(monkeypatch, mart_mod, "_mart")
    guard(monkeypatch, multipass, "_piv_jit")
    kw = dict(
        volume_mm=(-1.0, 1.0, -1.0, 1.0, -0.5, 0.5),
        voxel_mm=0.125,
        iterations=2,
        n_views=9,
        windows=(8,),
        overlaps=(4,),
    )
    s1, s2 = flow_settings(**kw), flow_settings(**kw, relaxation=0.6, view_blur=0.8, threshold=0.01)
    va, vb = (reconstruct_volume(views, GEOM, s) for s in (s1, s2))
    pair_field(va, vb, GRID, s1)
    pair_field(vb, va, GRID, s2)


def test_piv_float_settings_do_not_recompile(monkeypatch):
    a = jnp.asarray(np.random.default_rng(0).random((32, 32)), jnp.float32)
    b = jnp.roll(a, (1, 2), axis=(0, 1))
    guard(monkeypatch, multipass, "_piv_jit")
    s = PIVSettings(windows=(16, 8), overlaps=(8, 4))
    multipass.piv(a, b, settings=s)
    multipass.piv(
        a,
        b,
        settings=PIVSettings(
            windows=(16, 8), overlaps=(8, 4), median_eps=0.2, median_threshold=3.0
        ),
    )
    multipass.piv2d(
        a, b, (16, 8), (8, 4), median_eps=0.05
    )  # old keyword road, same static settings
    guard(monkeypatch, multipass, "_piv_stack")
    stack = jnp.stack([a, b])
    multipass.piv_stack(a, stack, settings=PIVSettings(windows=(16,), overlaps=(8,)))
    multipass.piv_stack(a, stack, (16,), (8,), median_threshold=1.5)


def test_piv3d_float_settings_do_not_recompile(monkeypatch):
    rng = np.random.default_rng(1)
    va, vb = (jnp.asarray(rng.random((20, 20, 20)), jnp.float32) for _ in range(2))
    guard(monkeypatch, multipass, "_piv_jit")
    multipass.piv3d(va, vb, (8,), (4,))
    multipass.piv3d(
        va, vb, settings=PIVSettings(windows=(8,), overlaps=(4,), median_eps=0.3, unbias=False)
    )


def test_kernels_trace_once(monkeypatch, volume):
    vol, pos = volume
    rng = np.random.default_rng(2)
    views = project.forward_project(GEOM, vol)
    moved = eqx.tree_at(lambda g: g.disparity, GEOM, GEOM.disparity + 0.25)  # inside the canvas box
    for name, public, arg in (
        ("_forward_project", project.forward_project, vol),
        ("_back_project", project.back_project, views),
    ):
        guard(monkeypatch, project, name)
        public(GEOM, arg)
        public(moved, 2.0 * arg)
    f = guard(monkeypatch, mart_mod, "mlos")
    f(GEOM, views)
    f(moved, 2.0 * views)
    guard(monkeypatch, views_mod, "_blur")
    views_mod.blur_views(views, 0.5)
    views_mod.blur_views(views, 0.8)
    guard(monkeypatch, views_mod, "_particle_views")
    proj = RayProjector(CAM)
    views_mod.particle_views(proj, UV, (16, 16), pos, sigma_px=0.7)
    views_mod.particle_views(proj, UV, (16, 16), pos + 0.1, sigma_px=0.9)
    f = guard(monkeypatch, views_mod, "surface_views")
    plate = synth.Plate(0.0, synth.DotGridTexture(0.5, 0.2), tilt_deg=10.0)
    f(CAM, plate, UV[:2])
    f(eqx.tree_at(lambda c: c.main_focal, CAM, CAM.main_focal + 1.0), plate, UV[:2] + 0.5)
    guard(monkeypatch, ideal, "_particle_volume")
    ideal.particle_volume(GRID, pos, sigma_vox=0.6)
    ideal.particle_volume(GRID, pos, sigma_vox=0.8)
    field = jnp.asarray(rng.normal(size=(6, 6, 2)), jnp.float32)
    guard(monkeypatch, validate, "_median_test")
    validate.normalized_median_test(field, eps=0.1, threshold=2.0)
    validate.normalized_median_test(field + 1, eps=0.2, threshold=1.5)
    img = jnp.asarray(rng.random((32, 32)), jnp.float32)
    grid = window_grid((32, 32), 16, 8)
    arrays = {
        "replace_outliers": (field, field[..., 0] > 0),
        "nanmedian": (field,),
        "correlate_windows": (img[None, :16, :16], img[None, 8:24, 8:24]),
        "find_peaks": (img[None, :16, :16],),
        "extract_windows": (img, grid),
        "extract_at": (img, jnp.array([[0, 0], [3, 4]]), (8, 8)),
        "resample": (field, [np.eye(6, dtype=np.float32)] * 2),
        "spline_coefficients": (img,),
        "warp": (img, jnp.stack([jnp.full((4,), 3.5), jnp.arange(4.0)])),
        "deform_pair": (img, img, jnp.zeros((32, 32, 2))),
    }
    mods = {
        "replace_outliers": validate,
        "nanmedian": validate,
        "correlate_windows": fft,
        "find_peaks": peak,
        "extract_windows": windows,
        "extract_at": windows,
        "resample": deform,
        "spline_coefficients": deform,
        "warp": deform,
        "deform_pair": deform,
    }
    for name, args in arrays.items():
        f = guard(monkeypatch, mods[name], name)
        f(*args)
        f(
            *jax.tree.map(
                lambda x: x + 1 if isinstance(x, jax.Array) and x.dtype == jnp.float32 else x, args
            )
        )
