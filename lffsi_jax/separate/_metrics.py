"""Separation quality against truth: PSNR (two formulas), q* (paper Eq. 6), SSIM (jitted).

All take ``true`` and ``est`` of the same shape ``(..., H, W)``; leading axes are frames and each
metric is returned per image (shape ``(...)``), so average over frames yourself.

* :func:`psnr` — the standard PSNR, ``10·log10(I_max² / MSE)`` dB.
* :func:`psnr_eq4` — the paper's Eq. 4 as printed, ``10·log10(I_max² / √MSE)`` = ``psnr/2 +
  5·log10(I_max²)``; report it only beside the standard one and say which is which.
* :func:`q_star` — reconstruction quality, Eq. 6: ``Σ I Î / √(Σ I² Σ Î²)``.
* :func:`ssim` — Wang et al. (2004) SSIM, the same computation as
  ``skimage.metrics.structural_similarity`` (uniform 7×7 window with sample covariance by default,
  or the 11-tap σ = 1.5 Gaussian window; reflect padding; the ``(win−1)/2`` border is excluded).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from lffsi_jax._types import FloatLike


def _check(true, est, name):
    if true.shape != est.shape or true.ndim < 2:
        raise ValueError(
            f"{name}: true {true.shape} and est {est.shape} must be equal (..., H, W) shapes"
        )


def mse(
    true: Float[ArrayLike, "... H W"], est: Float[ArrayLike, "... H W"]
) -> Float[ArrayLike, "..."]:
    """Mean squared error per image."""
    _check(true, est, "mse")
    d = jnp.asarray(true, jnp.float32) - jnp.asarray(est, jnp.float32)
    return jnp.mean(d * d, axis=(-2, -1))


def psnr(true, est, data_range: FloatLike) -> Float[ArrayLike, "..."]:
    """Standard PSNR in dB, ``10·log10(data_range² / MSE)`` (inf for identical images)."""
    return 10.0 * jnp.log10(jnp.float32(data_range) ** 2 / mse(true, est))


def psnr_eq4(true, est, data_range: FloatLike) -> Float[ArrayLike, "..."]:
    """The paper's Eq. 4 as printed: ``10·log10(data_range² / √MSE)`` (not the standard PSNR)."""
    return 10.0 * jnp.log10(jnp.float32(data_range) ** 2 / jnp.sqrt(mse(true, est)))


def q_star(true, est) -> Float[ArrayLike, "..."]:
    """Reconstruction quality (normalised correlation, Eq. 6) per image; 1 for ``est ∝ true``."""
    _check(true, est, "q_star")
    a, b = jnp.asarray(true, jnp.float32), jnp.asarray(est, jnp.float32)
    num = jnp.sum(a * b, axis=(-2, -1))
    return num / jnp.sqrt(jnp.sum(a * a, axis=(-2, -1)) * jnp.sum(b * b, axis=(-2, -1)))


def _kernel(gaussian: bool, win_size: int, sigma: FloatLike) -> tuple[np.ndarray, int]:
    if gaussian:
        radius = int(3.5 * sigma + 0.5)  # scipy.ndimage.gaussian_filter with truncate=3.5
        x = np.arange(-radius, radius + 1, dtype=np.float64)
        w = np.exp(-0.5 * (x / sigma) ** 2)
        return w / w.sum(), 2 * radius + 1
    if win_size < 3 or win_size % 2 == 0:
        raise ValueError(f"ssim: win_size must be odd and ≥ 3, got {win_size}")
    return np.full(win_size, 1.0 / win_size), win_size


def _filter2(img: Float[ArrayLike, "H W"], w: Array) -> Float[ArrayLike, "H W"]:
    """Separable correlation with scipy's 'reflect' (= NumPy 'symmetric') boundary."""
    r = (w.shape[0] - 1) // 2
    p = jnp.pad(img, r, mode="symmetric")
    h, wd = img.shape
    rows = sum(w[i] * p[:, i : i + wd] for i in range(w.shape[0]))
    return sum(w[i] * rows[i : i + h, :] for i in range(w.shape[0]))


@eqx.filter_jit
def ssim(
    true: Float[ArrayLike, "... H W"],
    est: Float[ArrayLike, "... H W"],
    data_range: FloatLike,
    *,
    gaussian_weights: bool = False,
    win_size: int = 7,
    sigma: FloatLike = 1.5,
    use_sample_covariance: bool = True,
    k1: FloatLike = 0.01,
    k2: FloatLike = 0.03,
) -> Float[ArrayLike, "..."]:
    """Mean SSIM per image, as ``skimage.metrics.structural_similarity(true, est, data_range=...,
    gaussian_weights=..., use_sample_covariance=...)``; Wang et al. (2004) use
    ``gaussian_weights=True, use_sample_covariance=False``."""
    _check(true, est, "ssim")
    w_np, win = _kernel(gaussian_weights, win_size, sigma)
    h, wd = true.shape[-2:]
    if min(h, wd) < win:
        raise ValueError(f"ssim: images {h}×{wd} are smaller than the {win}-pixel window")
    w = jnp.asarray(w_np, jnp.float32)
    npix = win * win
    cov_norm = npix / (npix - 1.0) if use_sample_covariance else 1.0
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    pad = (win - 1) // 2

    def one(a, b):
        a, b = a.astype(jnp.float32), b.astype(jnp.float32)
        f = lambda z: _filter2(z, w)  # noqa: E731
        ux, uy = f(a), f(b)
        vx = cov_norm * (f(a * a) - ux * ux)
        vy = cov_norm * (f(b * b) - uy * uy)
        vxy = cov_norm * (f(a * b) - ux * uy)
        s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
        return jnp.mean(s[pad : h - pad, pad : wd - pad])

    lead = true.shape[:-2]
    out = jax.vmap(one)(true.reshape(-1, h, wd), est.reshape(-1, h, wd))
    return out.reshape(lead)
