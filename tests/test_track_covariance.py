"""The covariance kinds of a patch fit (``_covariance.py``, ``_neighbours.py``) on a linear
model of one particle's patch, where the truth is analytic: the error of a linear least-squares
fit is ``δ = A⁻¹ Jᵀ e`` for the data's deviation ``e``, so the coverage of each kind's 1σ is
exact to the sampling. ``K`` views, 7 × 7 pixels each; a unit particle image of σ 0.8 px at
``(x + u_k z, y + v_k z)`` px in view ``k`` (the parameters x, y, z px, intensity, σ)."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax.track._covariance import chi2_scale, covariance
from lffsi_jax.track._neighbours import neighbour_covariance, neighbour_grid

_U = jnp.arange(-2.0, 3.0) * 0.25  # 5 × 5 views, ±0.5 px of parallax per px of z
UV = jnp.stack(jnp.meshgrid(_U, _U, indexing="xy"), -1).reshape(-1, 2)
K, R = UV.shape[0], 3
_O = jnp.arange(-R, R + 1.0)
PIX = jnp.stack(jnp.meshgrid(_O, _O, indexing="xy"), -1).reshape(-1, 2)  # (W2, 2)
MASK = jnp.ones((K, PIX.shape[0]), jnp.float32)
THETA = jnp.array([0.1, -0.2, 0.3, 1.0, 0.8], jnp.float32)
NOISE = 0.01
Z_RANGE = jnp.array([-3.0, 3.0], jnp.float32)  # the unmodelled particles' depths, px of z


def _images(x):
    """Positions ``(n, 3)`` px → unit images ``(n, K·W2)`` of σ 0.8 on the patch."""
    st = x[:, None, :2] + UV[None] * x[:, None, 2:3]  # (n, K, 2)
    d2 = jnp.sum((PIX[None, None] - st[:, :, None, :]) ** 2, axis=-1)
    return (jnp.exp(-0.5 * d2 / 0.64) / (2 * jnp.pi * 0.64)).reshape(x.shape[0], -1)


def _model(p):
    st = p[:2][None] + UV * p[2]  # (K, 2)
    d2 = jnp.sum((PIX[None] - st[:, None, :]) ** 2, axis=-1)
    return (p[3] * jnp.exp(-0.5 * d2 / p[4] ** 2) / (2 * jnp.pi * p[4] ** 2)).ravel()


JAC = jax.jacfwd(_model)(THETA)  # (K·W2, 5)
A_INV = jnp.linalg.inv(JAC.T @ JAC)
HAT = JAC @ A_INV @ JAC.T
XI = neighbour_grid(jnp.zeros(3), jnp.ones(2), Z_RANGE, R + 4)


@jax.jit
def _variances(e):
    """Realised error ``δ (5,)`` of the linear fit to ``e`` and each kind's variances."""
    r = e - HAT @ e  # the fit's residual
    delta = A_INV @ (JAC.T @ e)
    rss, dof = jnp.sum(r**2), JAC.shape[0] - 5.0
    cr1 = covariance(JAC, r, MASK, "sandwich")
    kinds = {
        "views": cr1 * chi2_scale(rss, dof, NOISE),
        "sandwich": cr1,
        "cr3": covariance(JAC, r, MASK, "cr3"),
        "noise": covariance(JAC, r, MASK, "noise"),
        "neighbours": neighbour_covariance(JAC, r, JAC.shape[0], XI, _images, NOISE),
    }
    return delta, {k: jnp.diagonal(v) for k, v in kinds.items()}


def _coverage(key, n: int, neighbours: int):
    """Coverage of x, y, z per kind, and mean δ² / mean variance, over ``n`` draws of pixel
    noise plus ``neighbours`` unmodelled unit particles uniform over the patch's reach and
    ``Z_RANGE``."""
    kp, kn = jax.random.split(key)
    lo = jnp.array([-R - 4.0, -R - 4.0, Z_RANGE[0]])
    hi = jnp.array([R + 4.0, R + 4.0, Z_RANGE[1]])
    pos = jax.random.uniform(kp, (n, max(neighbours, 1), 3), minval=lo, maxval=hi)
    light = jax.vmap(lambda x: jnp.sum(_images(x), axis=0))(pos) * (neighbours > 0)
    e = light + NOISE * jax.random.normal(kn, (n, JAC.shape[0]))
    delta, var = jax.vmap(_variances)(e)
    d2 = np.mean(delta[:, :3] ** 2, axis=0)
    cover = {k: np.mean(np.abs(delta[:, :3]) <= np.sqrt(v[:, :3]), axis=0) for k, v in var.items()}
    return cover, {k: d2 / np.mean(v[:, :3], axis=0) for k, v in var.items()}


def test_every_kind_covers_one_sigma_under_pixel_noise(key):
    cover, _ = _coverage(key, 400, 0)
    print({k: np.round(v, 3) for k, v in cover.items()})
    # 400 draws: binomial SE 2.3 % per axis; the band 68 ± 10 is 4 SE wide. The neighbour
    # kind's λ is clipped at 0, so it over-covers a little (measured 0.70–0.75)
    for k, v in cover.items():
        assert np.all((v > 0.58) & (v < 0.78)), (k, v)


def test_neighbour_kind_holds_light_coherent_across_views(key):
    """Three unmodelled particles per patch (their light coherent across all views, partly
    absorbed by the fit): the sandwich over views, which takes views as independent, and its
    leverage-corrected jackknife miss most of the error variance; the unmodelled-particle
    kind, whose model this is, holds it (mean δ² / mean σ² ≈ 1) and covers at least 68 %
    (more: the errors are heavy-tailed — most patches hold no close neighbour, a few a very
    close one — and a 1σ of the right variance then covers more than 68 %)."""
    cover, ratio = _coverage(key, 400, 3)
    print(
        {k: np.round(v, 3) for k, v in cover.items()}, {k: np.round(v, 2) for k, v in ratio.items()}
    )
    # measured (seed 0): ratio neighbours 1.28 / 1.28 / 1.19, sandwich 62 / 62 / 21, cr3 70 /
    # 71 / 22, views (CR1 × χ²) 2.1 / 2.1 / 0.72; coverage neighbours 80 / 80 / 87 %
    assert np.all((ratio["neighbours"] > 0.75) & (ratio["neighbours"] < 1.6)), ratio
    assert np.all(ratio["sandwich"] > 5) and np.all(ratio["cr3"] > 5), ratio
    assert np.all(cover["neighbours"] > 0.68), cover["neighbours"]
    assert np.mean(cover["sandwich"]) < 0.45 and np.mean(cover["cr3"]) < 0.45, cover


@settings(deadline=None, max_examples=12)
@given(seed=st.integers(0, 2**16), c=st.floats(0.1, 10.0), kind=st.sampled_from(range(5)))
def test_covariance_symmetric_psd_and_quadratic_in_the_residual(seed, c, kind):
    """Every kind is symmetric positive semi-definite and scales as c² when the residual (and
    with it the views' noise, for the kinds that use it) scales by c."""
    rng = np.random.default_rng(seed)
    e = _images(jnp.asarray(rng.uniform(-4, 4, (2, 3)), jnp.float32)).sum(0)
    e = e + NOISE * jnp.asarray(rng.normal(size=e.shape), jnp.float32)
    name = ("views", "sandwich", "cr3", "noise", "neighbours")[kind]
    v1, v2 = _full(e, NOISE, name), _full(c * e, c * NOISE, name)
    v1, v2 = np.asarray(v1, float), np.asarray(v2, float)
    scale = np.max(np.abs(v1))
    assert scale > 0
    np.testing.assert_allclose(v1, v1.T, atol=1e-5 * scale)
    assert np.linalg.eigvalsh(0.5 * (v1 + v1.T)).min() >= -1e-4 * scale
    # float32 through A⁻¹ (condition ≈ 1e3): relative 1e-3 of the largest entry
    np.testing.assert_allclose(v2, c**2 * v1, atol=2e-3 * c**2 * scale)


@partial(jax.jit, static_argnames="name")
def _full(e, noise, name: str):
    r = e - HAT @ e
    if name == "neighbours":
        return neighbour_covariance(JAC, r, JAC.shape[0], XI, _images, noise)
    v = covariance(JAC, r, MASK, "sandwich" if name == "views" else name)
    chi2 = chi2_scale(jnp.sum(r**2), JAC.shape[0] - 5.0, noise)
    return v * chi2 if name == "views" else v
