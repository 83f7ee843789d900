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
* ``"knee"`` (default): the knee of the log singular-value curve: the mode farthest below the
  chord from the first to the last (normalised) point of ``log σ_i`` against ``i``.
* ``"energy"``: the fewest modes whose cumulative energy fraction reaches ``energy`` (e.g. 0.99).

Which rule for surface/particle separation (benchmarks/table3.py, the paper's Section 5.2 scene):
the surface's modes form a geometric high-energy head (σ falling ≈ ×0.3–0.5 per mode) that meets
the particle bulk after ≈ 6–10 modes. The particle bulk is *not* a Marchenko–Pastur bulk: particle
images are spatially correlated (3×3-px blobs repeated under many microlenses) and advected by a
smooth flow, so the bulk decays slowly (σ_10/median ≈ 2 → σ_40/median ≈ 1.3) and ``"mendez"``
(τ ≈ 1.44·median at β ≈ 0.003) keeps 20–40 bulk modes, absorbing particles into the surface
(particle q* 0.94–0.96). ``"knee"`` finds the end of the head (K ≈ 9–10, within 3 modes of the
K that maximises particle q* against truth; particle q* 0.984–0.988). Use ``"knee"`` for particle
images; ``"mendez"`` suits white-noise-like residuals (its Gavish–Donoho threshold is MSE-optimal
for a low-rank matrix in white noise).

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


def _knee(pod: POD) -> int:
    s = np.asarray(pod.sigma, np.float64)
    s = s[s > 0]
    if s.size < 3:
        return 1
    y = np.log(s)
    y = (y - y[-1]) / max(y[0] - y[-1], np.finfo(float).tiny)
    x = np.arange(s.size) / (s.size - 1)
    return int(np.argmax(1.0 - x - y))  # index of the first bulk mode = number of modes before it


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
