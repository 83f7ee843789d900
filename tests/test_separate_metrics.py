"""Separation metrics against independent formulas and scikit-image."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from lffsi_jax.separate import mse, psnr, psnr_eq4, q_star, ssim


def pair(seed, shape=(2, 37, 45), noise=0.05):
    rng = np.random.default_rng(seed)
    a = rng.random(shape)
    return a.astype(np.float32), np.clip(a + noise * rng.standard_normal(shape), 0, 1).astype(
        np.float32
    )


@given(seed=st.integers(0, 1000))
def test_psnr_both_formulas(seed):
    a, b = pair(seed)
    m = np.mean((a.astype(np.float64) - b) ** 2, axis=(1, 2))
    ours = np.asarray(psnr(a, b, 1.0))
    # standard PSNR equals scikit-image's; float32 MSE → 1e-4 dB
    ref = [peak_signal_noise_ratio(a[i], b[i], data_range=1.0) for i in range(2)]
    np.testing.assert_allclose(ours, ref, atol=1e-4)
    np.testing.assert_allclose(np.asarray(mse(a, b)), m, rtol=1e-5)
    # Eq. 4 as printed: 10·log10(I²/√MSE); with I = 1 it is exactly half the standard PSNR
    np.testing.assert_allclose(
        np.asarray(psnr_eq4(a, b, 1.0)), 10 * np.log10(1.0 / np.sqrt(m)), atol=1e-4
    )
    np.testing.assert_allclose(np.asarray(psnr_eq4(a, b, 1.0)), ours / 2, atol=1e-4)


@given(seed=st.integers(0, 1000), scale=st.floats(0.1, 10.0))
def test_q_star(seed, scale):
    a, b = pair(seed)
    ref = np.sum(a * b.astype(np.float64), axis=(1, 2)) / np.sqrt(
        np.sum(a.astype(np.float64) ** 2, axis=(1, 2))
        * np.sum(b.astype(np.float64) ** 2, axis=(1, 2))
    )
    np.testing.assert_allclose(np.asarray(q_star(a, b)), ref, rtol=1e-5)
    # scale invariance and q*(I, I) = 1 (Cauchy–Schwarz equality)
    np.testing.assert_allclose(np.asarray(q_star(a, scale * a)), 1.0, rtol=1e-6)


@pytest.mark.parametrize(
    "gaussian,sample", [(False, True), (True, False), (True, True), (False, False)]
)
@given(seed=st.integers(0, 1000), noise=st.sampled_from([0.02, 0.3]))
def test_ssim_matches_skimage(gaussian, sample, seed, noise):
    a, b = pair(seed, noise=noise)
    ours = np.asarray(ssim(a, b, 1.0, gaussian_weights=gaussian, use_sample_covariance=sample))
    ref = [
        structural_similarity(
            a[i].astype(np.float64),
            b[i].astype(np.float64),
            data_range=1.0,
            gaussian_weights=gaussian,
            use_sample_covariance=sample,
        )
        for i in range(2)
    ]
    # float32 window sums against skimage's float64: agreement to 1e-5
    np.testing.assert_allclose(ours, ref, atol=1e-5)


def test_metric_shape_errors():
    a = np.zeros((3, 8, 8), np.float32)
    with pytest.raises(ValueError, match="must be equal"):
        q_star(a, a[:2])
    with pytest.raises(ValueError, match="smaller than"):
        ssim(a[:, :5, :5], a[:, :5, :5], 1.0)
