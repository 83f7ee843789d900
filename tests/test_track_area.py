"""The fit's pixel-area model (``LocateSettings(pixel_area=True)``, the default of ``lffsi
run``'s raw views): a particle image integrated over each view pixel against quadrature, and
the fit on lenslet-quantised views (what views decoded from raw frames hold: each view pixel
is one lenslet's light, so an in-focus particle is a one-pixel box), where the point-sampled
model loses the depth; the view-clustered covariance's coverage under model mismatch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax.flow import RayProjector, blur_views, particle_views
from lffsi_jax.optics import crop, imperx_b6620
from lffsi_jax.track import LocateSettings, refine_particles
from lffsi_jax.track._model import gaussian, peak, project_views

CAM = crop(imperx_b6620(), 32, 32)  # 0.154 mm lenslets in object space
LENS = float(CAM.object_pitch)
PROJ = RayProjector(CAM)
U = np.arange(-4.0, 5.0, 2.0, dtype=np.float32)
UV = np.stack(np.meshgrid(U, U, indexing="xy"), -1).reshape(-1, 2)  # 25 views


def _quadrature(d, sigma, n=64):
    """∫ over the pixel ``d ± ½`` (offset from the projection, (2,)) of a unit 2D Gaussian:
    midpoint rule on n × n sub-pixels."""
    o = (np.arange(n) + 0.5) / n - 0.5
    xs, ys = np.meshgrid(d[0] + o, d[1] + o)
    return np.mean(np.exp(-0.5 * (xs**2 + ys**2) / sigma**2)) / (2 * np.pi * sigma**2)


@settings(max_examples=25, deadline=None)
@given(
    sigma=st.sampled_from([0.15, 0.4, 0.9]),
    ds=st.floats(-2.0, 2.0),
    dt=st.floats(-2.0, 2.0),
)
def test_area_model_is_the_pixel_integral(sigma, ds, dt):
    pix = jnp.asarray([[0, 0]], jnp.int32)
    st_ = jnp.asarray([[-ds, -dt]], jnp.float32)
    got = float(gaussian(pix, st_, 2.0, sigma, area=True)[0])
    want = 2.0 * _quadrature(np.array([ds, dt]), sigma)
    # midpoint rule error ≲ (1/n)² × curvature: 1e-3 of the peak at σ = 0.15
    assert abs(got - want) <= 1e-3 * float(peak(2.0, sigma, area=True)) + 1e-6, (got, want)
    if abs(ds) < 1e-3 and abs(dt) < 1e-3:
        assert np.isclose(got, float(peak(2.0, sigma, area=True)), rtol=1e-4)


def _scene(n, seed):
    """``n`` particles ≥ 3.5 lenslets apart laterally in ±1.8 mm, ±2.5 mm in depth."""
    rng = np.random.default_rng(seed)
    pts = []
    while len(pts) < n:
        p = rng.uniform([-1.8, -1.8, -2.5], [1.8, 1.8, 2.5])
        if all(np.abs(p[:2] - q[:2]).max() > 3.5 * LENS for q in pts):
            pts.append(p)
    return np.asarray(pts, np.float32)


def _quantised_views(xyz, sigma, sub=8):
    """Views whose pixels integrate a Gaussian of ``sigma`` over the pixel (sub × sub samples
    of the point-sampled ``flow.particle_views`` at sub-pixel shifts of the projection)."""
    o = ((np.arange(sub) + 0.5) / sub - 0.5).astype(np.float32)
    total = 0.0
    for ds in o:
        for dt in o:
            shift = jnp.asarray([ds, dt], jnp.float32)

            def proj(p, u, shift=shift):
                return PROJ(p, u) + shift

            total = total + particle_views(proj, UV, (32, 32), xyz, sigma_px=sigma, radius=4)
    return total / sub**2


@pytest.fixture(scope="module")
def quantised():
    xyz = _scene(12, 3)
    views = _quantised_views(xyz, 0.15)
    noise = 0.01 * float(jnp.max(views))
    views = views + noise * jax.random.normal(jax.random.key(2), views.shape)
    start = xyz + np.random.default_rng(4).normal(0, [0.03, 0.03, 0.3], xyz.shape)
    return xyz, views, start.astype(np.float32)


def test_lenslet_quantised_views_need_the_area_model(quantised):
    xyz, views, start = quantised
    area = refine_particles(views, UV, PROJ, start, LocateSettings(sigma_px=0.3, pixel_area=True))
    point = refine_particles(views, UV, PROJ, start, LocateSettings(sigma_px=0.3))
    ea = np.abs(np.asarray(area.xyz) - xyz) / LENS
    ep = np.abs(np.asarray(point.xyz) - xyz) / LENS
    print("area", np.median(ea, 0), np.asarray(area.valid).sum(), "point", np.median(ep, 0),
          np.asarray(point.valid).sum())
    assert False
