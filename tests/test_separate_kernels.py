"""POD kernels: subspace recovery, rSVD vs dense SVD, snapshots vs rSVD, block-size invariance,
mode selection."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax.separate import (
    POD,
    choose_method,
    gavish_donoho_omega,
    gram,
    pod,
    rsvd,
    select_modes,
    separate,
    snapshots,
)

N, P, K = 48, 1200, 4  # fixed shapes: one compilation per kernel


def low_rank_plus_noise(rng, n=N, p=P, k=K, noise=0.05, mean=3.0):
    """X = mean + Σ_j s_j u_j v_jᵀ + noise with orthonormal u (n×k) and v (p×k): known modes."""
    u = np.linalg.qr(rng.standard_normal((n, k)))[0]
    v = np.linalg.qr(rng.standard_normal((p, k)))[0]
    s = np.geomspace(40.0, 10.0, k)
    x = (u * s) @ v.T + noise * rng.standard_normal((n, p))
    x = x + mean  # a constant image adds one more (dominant) mode
    return x.astype(np.float32), u, s


def max_angle(a, b) -> float:
    return float(
        np.max(scipy.linalg.subspace_angles(np.asarray(a, np.float64), np.asarray(b, np.float64)))
    )


@given(seed=st.integers(0, 10_000), noise=st.sampled_from([0.01, 0.05]))
def test_snapshots_recover_known_subspace(seed, noise):
    rng = np.random.default_rng(seed)
    x, u, _ = low_rank_plus_noise(rng, noise=noise)
    res = snapshots(x)
    ones = np.ones((N, 1)) / np.sqrt(N)
    # the constant image adds the direction 1/√n to the temporal span: compare span(u, 1)
    truth = np.linalg.qr(np.hstack([u, ones]))[0]
    # first-order perturbation: angle ≈ ‖U⊥ᵀ E V‖/σ_min ~ noise·√n/σ_min (σ_min = 10); allow 2×
    assert max_angle(res.temporal[:, : K + 1], truth) < 2 * noise * np.sqrt(N) / 10.0


def test_rsvd_matches_dense_svd(key, rng):
    x, _, _ = low_rank_plus_noise(rng)
    s_ref = np.linalg.svd(x.astype(np.float64), compute_uv=False)
    u_ref = np.linalg.svd(x.astype(np.float64), full_matrices=False)[0]
    res = rsvd(x, K + 1, key, oversample=10, power_iters=2)
    # signal modes stand 50× above the noise bulk: after 2.5 power iterations the Ritz values are
    # exact to float32 (relative 1e-5) and the subspace to ~1e-3 rad
    np.testing.assert_allclose(np.asarray(res.sigma), s_ref[: K + 1], rtol=1e-5)
    assert max_angle(res.temporal, u_ref[:, : K + 1]) < 1e-3


def test_rsvd_small_sigma_survive_a_bright_mean(key, rng):
    # a mean image 100× the modes (σ₅/σ₁ ≈ 4e-4): the float32 Gram X Xᵀ loses the small σ to
    # ~ε·(σ₁/σ_i)² (NumPy's float32 snapshots: ~1e-2, checked so the case is not vacuous); rSVD's
    # products carry ~ε·σ₁/σ_i and the float64 Ritz eigenproblem adds nothing (measured ~1e-6)
    x, _, _ = low_rank_plus_noise(rng, mean=100.0)
    s_ref = np.linalg.svd(x.astype(np.float64), compute_uv=False)[: K + 1]
    peer = np.sqrt(np.maximum(np.linalg.eigh(x @ x.T)[0][::-1][: K + 1], 0))
    assert np.max(np.abs(peer / s_ref - 1)) > 1e-3
    res = rsvd(x, K + 1, key, oversample=10, power_iters=2)
    np.testing.assert_allclose(np.asarray(res.sigma), s_ref, rtol=1e-5)


def test_rsvd_default_three_passes_reach_float32_over_a_small_gap(key, rng):
    # a bright mean + 6 modes over a flat noise bulk (the 7th σ ≈ 2.2× the bulk's top): the
    # default 3 passes (q = 1, oversample 5) of block Krylov reach 4.9e-6 on the 7th σ; HMT's
    # subspace iteration with the same passes (the previous kernel) missed it by 3.8e-3
    n, p, k = 120, 6000, 6
    u = np.linalg.qr(rng.standard_normal((n, k)))[0]
    v = np.linalg.qr(rng.standard_normal((p, k)))[0]
    s = np.geomspace(400.0, 40.0, k)
    noise = rng.standard_normal((n, p))
    noise *= 20.0 / np.linalg.norm(noise, 2)  # bulk top σ = 20 = σ₆ / 2
    x = ((u * s) @ v.T + noise + 50.0).astype(np.float32)
    ref = np.linalg.svd(x.astype(np.float64), compute_uv=False)[: k + 1]
    res = rsvd(x, k + 1, key)
    np.testing.assert_allclose(np.asarray(res.sigma)[:k], ref[:k], rtol=2e-6)
    np.testing.assert_allclose(np.asarray(res.sigma)[k], ref[k], rtol=2e-5)
    ref_u = np.linalg.svd(x.astype(np.float64), full_matrices=False)[0][:, : k + 1]
    assert max_angle(res.temporal[:, :k], ref_u[:, :k]) < 1e-3  # the 7th: ~√(its σ error)
    assert max_angle(res.temporal, ref_u) < 1e-2


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 10_000), q=st.integers(0, 2), oversample=st.integers(0, 6))
def test_rsvd_ritz_values_are_lower_bounds_with_orthonormal_modes(seed, q, oversample):
    # Rayleigh–Ritz over any subspace: σ_i(Ritz) ≤ σ_i(X) (Cauchy interlacing) and U orthonormal
    rng = np.random.default_rng(seed)
    x, _, _ = low_rank_plus_noise(rng, noise=0.5)
    ref = np.linalg.svd(x.astype(np.float64), compute_uv=False)
    res = rsvd(x, K + 1, jax.random.key(seed), oversample=oversample, power_iters=q)
    sig = np.asarray(res.sigma, np.float64)
    assert np.all(sig <= ref[: K + 1] * (1 + 2e-6))
    assert np.all(np.diff(sig) <= 0)
    um = np.asarray(res.temporal, np.float64)
    np.testing.assert_allclose(um.T @ um, np.eye(K + 1), atol=1e-5)


def test_rsvd_full_rank_is_exact(key, rng):
    x = rng.standard_normal((12, 300)).astype(np.float32)
    res = rsvd(x, 12, key, oversample=0, power_iters=0)
    # l = n: the sketch spans everything, so the Ritz step is an exact (float32) SVD
    np.testing.assert_allclose(
        np.asarray(res.sigma), np.linalg.svd(x.astype(np.float64), compute_uv=False), rtol=2e-5
    )


def test_snapshots_match_dense_svd_and_rsvd(key, rng):
    x, _, _ = low_rank_plus_noise(rng)
    s_ref = np.linalg.svd(x.astype(np.float64), compute_uv=False)
    snap = snapshots(x)
    # centred accumulation + float64 eigh: the whole spectrum to float32 accuracy (incl. the bulk,
    # σ ≈ 2 against σ₁ ≈ 800: relative error ≲ ε·σ₁/σ ≈ 1e-4)
    np.testing.assert_allclose(np.asarray(snap.sigma), s_ref, rtol=1e-4)
    r = rsvd(x, K + 1, key, power_iters=2)
    np.testing.assert_allclose(np.asarray(r.sigma), np.asarray(snap.sigma[: K + 1]), rtol=1e-5)
    assert max_angle(r.temporal, snap.temporal[:, : K + 1]) < 1e-3


@settings(max_examples=4)
@given(block=st.sampled_from([100, 517]))
def test_block_size_does_not_change_result(block):
    rng = np.random.default_rng(block)
    x, _, _ = low_rank_plus_noise(rng)
    c_ref = x.astype(np.float64) @ x.T.astype(np.float64)
    c = gram(x, block)
    # float32 products, Kahan-summed blocks: |ΔC| ≤ ~1e-6·max|C| whatever the block size
    assert np.max(np.abs(c - c_ref)) < 1e-6 * np.max(np.abs(c_ref))
    key = jax.random.key(1)
    a, b = rsvd(x, K + 1, key, block_size=block), rsvd(x, K + 1, key, block_size=None)
    np.testing.assert_allclose(
        np.asarray(a.sigma), np.asarray(b.sigma), rtol=1e-5
    )  # float rounding only
    np.testing.assert_allclose(
        np.abs(np.asarray(a.temporal)), np.abs(np.asarray(b.temporal)), atol=1e-4
    )


def test_rsvd_reproducible_with_key(rng):
    x, _, _ = low_rank_plus_noise(rng)
    a, b = rsvd(x, 3, jax.random.key(7)), rsvd(x, 3, jax.random.key(7))
    assert np.array_equal(np.asarray(a.temporal), np.asarray(b.temporal))


def test_separate_reconstruction_identity(rng):
    x, _, _ = low_rank_plus_noise(rng)
    res = snapshots(x)
    s, p = separate(x.reshape(N, 30, 40), res.temporal[:, :3])
    u = np.asarray(res.temporal[:, :3], np.float64)
    s_ref = u @ (u.T @ x.astype(np.float64))
    np.testing.assert_allclose(
        np.asarray(s).reshape(N, -1), s_ref, atol=2e-4
    )  # float32 GEMM of |x| ≈ 3
    np.testing.assert_allclose(np.asarray(p).reshape(N, -1), np.maximum(x - s_ref, 0), atol=2e-4)
    # all modes: the surface is the data itself, nothing left for the particles
    s_all, p_all = separate(x, res.temporal)
    assert np.max(np.abs(np.asarray(s_all) - x)) < 1e-3 and np.max(np.asarray(p_all)) < 1e-3


def test_select_modes_rules(rng):
    x, _, _ = low_rank_plus_noise(rng)
    res = snapshots(x)
    # K orthogonal modes + the constant image stand far above the noise bulk: K + 1
    assert select_modes(res, "mendez") == K + 1
    assert select_modes(res, "knee") == K + 1
    frac = np.asarray(res.energy_fraction(), np.float64)
    k99 = select_modes(res, "energy", energy=0.99)
    assert frac[:k99].sum() >= 0.99 > frac[: k99 - 1].sum()
    # truncated (rSVD) spectrum: the residual-energy bulk estimate gives the same count
    assert select_modes(rsvd(x, 12, jax.random.key(0), power_iters=2), "mendez") == K + 1
    assert gavish_donoho_omega(1.0) == pytest.approx(
        2.86, abs=0.01
    )  # Gavish & Donoho (2014), β = 1


@pytest.mark.parametrize("n", [5, 8, 12, 30, 60, 300])
def test_knee_static_surface_is_one_mode(n):
    """A static plate behind moving particles: the mean image, then a flat, noisy particle bulk
    (σ ≈ 0.1 σ₁ ± 1 %). ``knee`` keeps the one surface mode at any frame count. (A two-power-law
    split tried in its place took 3–54 modes here: a two-point head fits any noise.)"""
    rng = np.random.default_rng(n)
    for _ in range(5):
        bulk = np.sort(0.1 * (1 + 0.01 * rng.standard_normal(n - 1)))[::-1]
        sigma = np.r_[1.0, bulk]
        pod = POD(
            jnp.asarray(sigma, jnp.float32), jnp.zeros((n, n)), jnp.float32(1), 10_000, "rsvd"
        )
        assert select_modes(pod, "knee") == 1


def test_pod_dispatch_and_errors(rng, key):
    x, _, _ = low_rank_plus_noise(rng)
    assert choose_method(48, None) == "snapshots" and choose_method(2000, 10) == "rsvd"
    assert pod(x).method == "snapshots"
    assert pod(x, method="rsvd", rank=5, key=key).rank == 5
    with pytest.raises(ValueError, match="only 48 frames"):
        pod(x, rank=60)
    with pytest.raises(ValueError, match="PRNG key"):
        pod(x, method="rsvd", rank=3)
    with pytest.raises(ValueError, match="at least 2 frames"):
        pod(x[:1])
    bad = x.copy()
    bad[5, 3] = np.nan
    with pytest.raises(ValueError, match=r"frames \[5\]"):
        pod(bad)
    bad = x.copy()
    bad[7] = 0
    with pytest.raises(ValueError, match=r"frames \[7\] are all zero"):
        pod(bad)
