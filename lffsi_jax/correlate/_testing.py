"""Synthetic PIV images for tests and benchmarks (numpy, analytic, no JAX).

Particles are Gaussian spots of e^-2 diameter ``d`` (σ = d / 4) integrated exactly over the
pixel area (products of erf differences), in 2D or 3D. Pairs use symmetric particle motion:
a particle whose mid-point is ``p`` sits at ``p - u(p)/2`` in image a and ``p + u(p)/2`` in
image b, so the true displacement at position ``x`` (the centre of a symmetrically deformed
window) is ``u(x)`` to second order.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.special import erf

from lffsi_jax._types import FloatLike, NumArray


def render(
    shape: tuple[int, ...],
    positions: NumArray,
    diameter: FloatLike = 2.0,
    intensity: float | NumArray = 1.0,
) -> np.ndarray:
    """Image/volume of Gaussian particles at ``positions`` (``(n, ndim)`` px, array-axis order)."""
    shape = tuple(int(s) for s in shape)
    ndim = len(shape)
    pos = np.asarray(positions, np.float64).reshape(-1, ndim)
    sigma = diameter / 4.0
    r = math.ceil(3.0 * sigma) + 1
    offs = np.arange(-r, r + 1)
    base = np.rint(pos).astype(np.int64)
    amp = np.broadcast_to(np.asarray(intensity, np.float64), (len(pos),))
    weights = amp.reshape(-1, *([1] * ndim))
    inside = np.ones((len(pos),) + (len(offs),) * ndim, bool)
    flat = np.zeros_like(inside, dtype=np.int64)
    stride = 1
    for k in reversed(range(ndim)):
        idx = base[:, k : k + 1] + offs[None, :]  # (n, m)
        lo = (idx - 0.5 - pos[:, k : k + 1]) / (math.sqrt(2.0) * sigma)
        hi = (idx + 0.5 - pos[:, k : k + 1]) / (math.sqrt(2.0) * sigma)
        e = 0.5 * (erf(hi) - erf(lo))
        shp = [len(pos)] + [1] * ndim
        shp[1 + k] = len(offs)
        weights = weights * e.reshape(shp)
        inside = inside & ((idx >= 0) & (idx < shape[k])).reshape(shp)
        flat = flat + (idx * stride).reshape(shp)
        stride *= shape[k]
    out = np.bincount(
        flat[inside],
        weights=np.broadcast_to(weights, inside.shape)[inside],
        minlength=int(np.prod(shape)),
    )
    return out.reshape(shape).astype(np.float32)


def particle_pair(
    shape: tuple[int, ...],
    displacement: Callable[[np.ndarray], NumArray] | NumArray,
    rng: np.random.Generator,
    *,
    diameter: FloatLike = 2.0,
    density: FloatLike = 0.05,
    noise: FloatLike = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A PIV pair: ``density`` particles per pixel (voxel), uniformly placed, moved by
    ``displacement`` (a constant ``(ndim,)`` vector in px, or a function mapping ``(n, ndim)``
    mid-point positions to ``(n, ndim)`` displacements). Optional Gaussian noise of std
    ``noise`` (in units of the peak particle intensity ~1)."""
    shape = tuple(int(s) for s in shape)
    ndim = len(shape)
    margin = 8.0
    lo = -margin * np.ones(ndim)
    hi = np.array(shape, np.float64) + margin
    n = rng.poisson(density * np.prod(hi - lo))
    mid = lo + (hi - lo) * rng.random((n, ndim))
    u = displacement(mid) if callable(displacement) else np.broadcast_to(displacement, mid.shape)
    amp = 0.5 + 0.5 * rng.random(n)  # particles of varying brightness (depth in the sheet)
    a = render(shape, mid - 0.5 * u, diameter, amp)
    b = render(shape, mid + 0.5 * u, diameter, amp)
    if noise > 0:
        a = a + rng.normal(0.0, noise, a.shape).astype(np.float32)
        b = b + rng.normal(0.0, noise, b.shape).astype(np.float32)
    return a, b


def sine_field(amplitude: FloatLike = 2.0, wavelength: FloatLike = 128.0):
    """Smooth 2D test field: ``u_y = A sin(2π x / λ)``, ``u_x = A cos(2π y / λ)`` (px)."""

    def f(p: NumArray) -> np.ndarray:
        y, x = p[..., 0], p[..., 1]
        k = 2.0 * np.pi / wavelength
        return np.stack([amplitude * np.sin(k * x), amplitude * np.cos(k * y)], -1)

    return f


def lamb_oseen(centre: tuple[float, float], core: FloatLike = 24.0, peak: FloatLike = 3.0):
    """2D Lamb–Oseen vortex displacement (px) about ``centre`` (row, col): tangential
    ``u(r) = (Γ/2π) (1 - exp(-r²/core²)) / r``, scaled so that its maximum, at r ≈ 1.12 core,
    is ``peak``."""
    cy, cx = centre
    circ = peak * core / 0.638  # Γ/2π; max of (1 - e^{-s²})/s is 0.638 at s = 1.121

    def f(p: NumArray) -> np.ndarray:
        dy, dx = p[..., 0] - cy, p[..., 1] - cx
        r2 = np.maximum(dy * dy + dx * dx, 1e-12)
        g = circ * (1.0 - np.exp(-r2 / core**2)) / r2
        return np.stack([g * dx, -g * dy], -1)

    return f
