"""Automatic number of surface modes ``k`` from a POD spectrum (a Python int: it sets shapes).

Three rules; ``select_modes(pod, rule)`` dispatches.

* ``"mendez"``: the separation assumption of Mendez et al. (2017), "POD-based background
  removal for PIV", made quantitative with random-matrix theory. Spatially random particles spread
  their energy evenly over all modes, so their part of the spectrum is a flat Marchenko–Pastur bulk,
  and the coherent surface/background lives in the modes that stand out above it. We keep the modes
  above the Gavish & Donoho (2014) optimal hard threshold for an unknown noise level,
  ``τ = ω(β)·σ_bulk`` with ``β = n_frames/n_pixels`` and ``ω(β) ≈ 0.56β³ − 0.95β² + 1.82β + 1.43``.
  ``σ_bulk`` is the median singular value when the full spectrum is known (method of snapshots);
  with a truncated spectrum (randomized SVD) it is the root-mean bulk eigenvalue estimated from the
  energy left outside the computed modes, ``√((‖X‖² − Σσ²)/(n − r))``. This is our formalisation of
  Mendez et al.'s criterion, not a transcription of their code.
* ``"knee"`` (default): where the surface's steep head meets the particles' shallow bulk, both
  power laws. The split ``k`` minimises the squared misfit of two lines to ``log σ_i`` against
  ``log i``: one over modes 2 … k (mode 1, the mean image, is surface at any level and is not
  fitted), one over the bulk, its points weighted by ``log((i + 2)/(i + 1))`` so that each decade
  of modes counts once. The answer does not depend on how many modes were computed. The chord
  knee it replaces (the mode farthest below the line from the first to the last point of
  ``log σ`` against ``i``) moved with the frame count: K = 5 at 60 frames and 9 at 300 on the
  same scene (benchmarks/pod_study.py), 7 → 10 over 100 → 500 modes of Table 3.
* ``"energy"``: the fewest modes whose cumulative energy fraction reaches ``energy`` (e.g. 0.99).

Which rule for surface/particle separation (benchmarks/table3.py, the paper's Section 5.2 scene):
the surface's modes form a steep high-energy head (σ falling ×0.2 at first, ×0.6 by mode 7)
that meets the particle bulk after 7–8 modes. The particle bulk is *not* a Marchenko–Pastur
bulk: particle images are spatially correlated (3×3-px blobs repeated under many microlenses)
and advected by a smooth flow, so the bulk decays slowly (σ_10/median ≈ 2 → σ_40/median ≈ 1.3)
and ``"mendez"`` (τ ≈ 1.44·median at β ≈ 0.003) keeps 20–41 bulk modes, absorbing particles
into the surface (particle q* 0.97–0.98). ``"knee"`` finds the end of the head (K = 7–8, the
K that maximises particle q* against the truth or one fewer at the same q*; particle q*
0.99–1.00). Use ``"knee"`` for particle images; ``"mendez"`` suits white-noise-like residuals
(its Gavish–Donoho threshold is MSE-optimal for a low-rank matrix in white noise).

Mode 1 (≈ the mean image, which contains the mean particle glow too) always counts as surface.
"""

from __future__ import annotations

import numpy as np

from lffsi_jax._types import FloatLike
from lffsi_jax.separate._result import POD

RULES = ("mendez", "knee", "energy")


def gavish_donoho_omega(beta: FloatLike) -> float:
    """``ω(β)`` of the optimal hard singular-value threshold for unknown noise
    (β = short side / long side)."""
    return 0.56 * beta**3 - 0.95 * beta**2 + 1.82 * beta + 1.43


def bulk_level(pod: POD) -> float:
    """Singular value of the random (particle) bulk: the median σ (full spectrum) or the
    residual-energy RMS."""
    s = np.asarray(pod.sigma, np.float64)
    n = pod.n_frames
    if pod.rank >= n:
        return float(np.median(s))
    resid = max(float(pod.energy) - float(np.sum(s**2)), 0.0)
    return float(np.sqrt(resid / (n - pod.rank)))


def _mendez(pod: POD) -> int:
    beta = min(pod.n_frames, pod.n_pixels) / max(pod.n_frames, pod.n_pixels)
    tau = gavish_donoho_omega(beta) * bulk_level(pod)
    return int(np.sum(np.asarray(pod.sigma) > tau))


def _line_misfit(x, y, w):
    """Weighted least-squares misfit of the best line ``y ≈ a + b x`` over every prefix
    ``[:k]`` of the points (``k = 1 … len``)."""
    x = x - np.average(x, weights=w)
    y = y - np.average(y, weights=w)
    s0, sx, sy = np.cumsum(w), np.cumsum(w * x), np.cumsum(w * y)
    sxx, sxy, syy = np.cumsum(w * x * x), np.cumsum(w * x * y), np.cumsum(w * y * y)
    vx = sxx - sx**2 / s0
    cov = sxy - sx * sy / s0
    slope = np.divide(cov**2, vx, out=np.zeros_like(vx), where=vx > 1e-12 * sxx.max())
    return np.maximum(syy - sy**2 / s0 - slope, 0.0)


def _knee(pod: POD) -> int:
    s = np.asarray(pod.sigma, np.float64)
    s = s[s > 0]
    if s.size < 4:
        return 1
    y, i = np.log(s), np.arange(s.size, dtype=np.float64)
    x = np.log(i + 1.0)
    # mode 1 (the mean image, its level set by the mean brightness) is surface and not fitted
    head = np.r_[0.0, _line_misfit(x[1:], y[1:], np.ones_like(x[1:]))]  # [k - 1]: modes 1 … k − 1
    w = np.log((i + 2.0) / (i + 1.0))
    bulk = _line_misfit(x[::-1], y[::-1], w[::-1])[::-1]  # bulk[k]: modes k …
    k = np.arange(1, s.size - 1)  # at least two bulk modes
    cost = head[k - 1] + bulk[k]
    # exact ties (a two-mode head fits any two points): the shorter head
    return int(k[np.flatnonzero(cost <= cost.min() + 1e-9 * np.var(y))[0]])


def _energy(pod: POD, energy: FloatLike) -> int:
    if not 0.0 < energy <= 1.0:
        raise ValueError(f"energy must be in (0, 1], got {energy}")
    cum = np.cumsum(np.asarray(pod.energy_fraction(), np.float64))
    return int(np.searchsorted(cum, energy * (1 - 1e-12)) + 1)


def select_modes(pod: POD, rule: str = "knee", *, energy: FloatLike = 0.99) -> int:
    """Number of surface modes ``k`` (``1 ≤ k ≤ rank``; ``k < n_frames`` so particles remain)."""
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    k = {"mendez": _mendez, "knee": _knee}[rule](pod) if rule != "energy" else _energy(pod, energy)
    return int(np.clip(k, 1, min(pod.rank, pod.n_frames - 1)))
