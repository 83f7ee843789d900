"""The fit's pixel-area model (``LocateSettings(pixel_area=True)``, the default of ``lffsi
run``'s raw views): a particle image integrated over each view pixel against quadrature, and
the fit on lenslet-quantised views (what views decoded from raw frames hold: each view pixel
is one lenslet's light, so an in-focus particle is a one-pixel box), where the point-sampled
model loses the depth; the depth search's start from seeds far off in depth; the
view-clustered covariance's coverage under model mismatch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax.flow import RayProjector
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


def _quantised_views(xyz, sigma, sub=8, radius=4):
    """Views whose pixels integrate a unit Gaussian of ``sigma`` over the pixel (midpoint rule,
    sub × sub samples; drawn within ``radius`` px of each projection)."""
    st_ = np.asarray(jax.vmap(lambda p: project_views(PROJ, UV, p, 1))(jnp.asarray(xyz)))
    o = (np.arange(sub) + 0.5) / sub - 0.5
    r = np.arange(-radius, radius + 1)
    views = np.zeros((len(UV), 32, 32))
    for n, k in np.ndindex(st_.shape[:2]):
        c = np.round(st_[n, k]).astype(int)
        cs, ct = c[0] + r, c[1] + r
        # per axis: mean over sub-pixel samples of the 1D Gaussian, (2R + 1,) each
        gs = np.exp(-0.5 * ((cs[:, None] + o[None] - st_[n, k, 0]) / sigma) ** 2).mean(1)
        gt = np.exp(-0.5 * ((ct[:, None] + o[None] - st_[n, k, 1]) / sigma) ** 2).mean(1)
        img = np.outer(gt, gs) / (2 * np.pi * sigma**2)
        ok_t, ok_s = (ct >= 0) & (ct < 32), (cs >= 0) & (cs < 32)
        views[k][np.ix_(ct[ok_t], cs[ok_s])] += img[np.ix_(ok_t, ok_s)]
    return jnp.asarray(views, jnp.float32)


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
    ea = np.median(np.abs(np.asarray(area.xyz) - xyz), 0) / LENS
    ep = np.median(np.abs(np.asarray(point.xyz) - xyz), 0) / LENS
    # measured (σ 0.15 lenslet-quantised images, 1 % noise, 12 particles): area model median
    # |error| 0.009 / 0.007 / 0.19 microlenses (x, y, z), all valid; the point-sampled model
    # 0.046 / 0.020 / 1.50 (the calibrated raw views' failure, ptv_locate's 3.0 ml σ)
    assert ea[2] < 0.4 and ep[2] > 3 * ea[2], (ea, ep)
    assert np.all(ea[:2] < 0.03) and np.asarray(area.valid).all(), ea


def test_depth_search_recovers_depth_far_off(quantised):
    # seeds 16 microlenses (2.5 mm) off in depth, alternately in front and behind (MART's
    # elongation: its seeds lie ≈ 10 ml off on calibrated raw views), 0.2 ml off laterally
    xyz, views, _ = quantised
    sign = np.where(np.arange(len(xyz)) % 2, 1.0, -1.0)
    lateral = np.random.default_rng(4).normal(0, 0.2 * LENS, (len(xyz), 2))
    start = (xyz + np.c_[lateral, 16 * LENS * sign]).astype(np.float32)
    s = dict(sigma_px=0.3, pixel_area=True)
    plain = refine_particles(views, UV, PROJ, start, LocateSettings(**s))
    found = refine_particles(
        views, UV, PROJ, start, LocateSettings(search_samples=32, search_mm=3.0, **s)
    )
    ep = np.abs(np.asarray(plain.xyz) - xyz)[:, 2] / LENS
    es = np.abs(np.asarray(found.xyz) - xyz)[:, 2] / LENS
    # measured: the local fit alone ends 9.3 ml off for one of the 12 (the others ≤ 1.2 ml,
    # median 0.19); from the search every one ends ≤ 1.3 ml off (median 0.24)
    assert ep.max() > 4.0, ep
    assert es.max() < 2.0 and np.median(es) < 0.4, es


def test_view_clustered_covariance_covers_correlated_errors(rng):
    """A linear least-squares patch fit (the fit's Gauss–Newton step at its solution) whose
    residual holds pixel noise plus an error shared by each view's pixels (model mismatch):
    the view-clustered covariance's 1σ covers 68 % of the parameter errors, the noise-only
    ``(JᵀJ)⁻¹ s²`` far fewer; under pure noise both cover 68 %."""
    from lffsi_jax.track._fit import covariance

    k, w = 25, 49
    mask = jnp.ones((k, w))
    cov_fn = jax.jit(jax.vmap(covariance, (0, 0, None, None)), static_argnums=3)
    base = rng.normal(size=(k, w, 5))
    trials = 400
    jac = base[None] * (1 + 0.2 * rng.normal(size=(trials, k, 1, 5)))  # (T, K, W, 5)
    noise = 0.05 * rng.normal(size=(trials, k, w))
    # model mismatch: each view's image displaced by its own small error δ_k (calibration,
    # blur asymmetry), a residual J_k δ_k correlated over the view's pixels
    shared = np.einsum("tkwp,tkp->tkw", jac, 0.05 * rng.normal(size=(trials, k, 5)))
    j = jac.reshape(trials, k * w, 5)
    for e, want_noise in ((noise, (0.6, 0.76)), (noise + shared, (0.0, 0.45))):
        e = e.reshape(trials, -1)
        # θ̂ − θ of y = Jθ + e; residual at the solution r = e − J(θ̂ − θ)
        a, b = np.einsum("tmp,tmq->tpq", j, j), np.einsum("tmp,tm->tp", j, e)
        err = np.linalg.solve(a, b[..., None])[..., 0]
        r = e - np.einsum("tmp,tp->tm", j, err)
        args = (jnp.asarray(j, jnp.float32), jnp.asarray(r, jnp.float32), mask)
        views = np.sqrt(np.diagonal(np.asarray(cov_fn(*args, "views")), axis1=1, axis2=2))
        pix = np.sqrt(np.diagonal(np.asarray(cov_fn(*args, "noise")), axis1=1, axis2=2))
        cv, cn = np.mean(np.abs(err) <= views), np.mean(np.abs(err) <= pix)
        # measured: pure noise 0.70 (views) / 0.68 (noise); mismatch 0.71 / 0.24. 2000 samples:
        # standard error of a coverage 0.01; a 25-cluster estimate's t-like tails move it ≈ 2 %
        assert 0.6 < cv < 0.76, (cv, cn)
        assert want_noise[0] < cn < want_noise[1], (cv, cn)
