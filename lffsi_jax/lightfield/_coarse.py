"""Coarse lattice from a white image: pitch, rotation and phase from its Fourier spectrum.

The white image of a microlens array is periodic, so its power spectrum has peaks at the
reciprocal lattice vectors. The two shortest independent ones give the basis (pitch, rotation,
rectangular vs hexagonal), the phase of the Fourier coefficients there gives a lattice point.
This stage runs once per calibration on a central crop (≤ 1024² px) and sets the grid's shape,
so it runs eagerly; the per-lenslet refinement (``_refine``) is jitted.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from lffsi_jax._types import FloatLike, NumArray

_MAX_CROP = 1024
_SIGNIFICANCE = 200.0  # lattice peak / median spectral power: noise alone gives ≲ 20


def _peak_subbin(p: NumArray, iy: int, ix: int) -> tuple[float, float]:
    """Sub-bin peak position by a parabola through the log power along each axis."""

    def vertex(a, b, c):
        a, b, c = (math.log(max(v, 1e-30)) for v in (a, b, c))
        den = a - 2 * b + c
        return 0.0 if den >= 0 else float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))

    n = p.shape[0]
    dy = vertex(p[(iy - 1) % n, ix], p[iy, ix], p[(iy + 1) % n, ix])
    dx = vertex(p[iy, (ix - 1) % n], p[iy, ix], p[iy, (ix + 1) % n])
    return iy + dy, ix + dx


def reciprocal_peaks(white: NumArray, pitch_px: FloatLike | None, name: str):
    """Significant spectral peaks of the central crop: (k (m, 2) cycles/px as (kx, ky), power (m,),
    crop origin (2,) px, crop) sorted by |k|."""
    h, w = white.shape
    n = min(h, w, _MAX_CROP)
    if n < 32:
        raise ValueError(f"{name}: image {w}×{h} px is too small to show a lenslet lattice")
    y0, x0 = (h - n) // 2, (w - n) // 2
    crop = np.asarray(white[y0 : y0 + n, x0 : x0 + n], dtype=np.float64)
    crop = crop - crop.mean()
    win = np.hanning(n)
    spec = np.fft.fftshift(np.fft.fft2(crop * np.outer(win, win)))
    freqs = (np.arange(n) - n // 2) / n
    kx, ky = np.meshgrid(freqs, freqs, indexing="xy")
    kr = np.hypot(kx, ky)
    # high-pass (1 − Gaussian of σ = n/16 px) removes the vignetting envelope near DC
    power = np.abs(spec) ** 2 * (1.0 - np.exp(-2 * (np.pi * n / 16) ** 2 * kr**2)) ** 2
    if pitch_px is None:
        band = (kr > 8.0 / n) & (kr < 1.0 / 2.5)
    else:
        band = (kr > 0.75 / pitch_px) & (kr < 1.3 * 2 / math.sqrt(3) / pitch_px)
    power = np.where(band, power, 0.0)
    ref = np.median(power[band]) if band.any() else 0.0
    pmax = power.max()
    if not np.isfinite(pmax) or pmax <= 0 or pmax < _SIGNIFICANCE * max(ref, 1e-30):
        ratio = pmax / max(ref, 1e-30)
        raise ValueError(
            f"{name}: the white image shows no microlens lattice (strongest periodic component is "
            f"{ratio:.1f}× the median spectral power, need ≥ {_SIGNIFICANCE:.0f}); check that it "
            "is a flat-field image of the microlens array, in focus and not saturated"
            + ("" if pitch_px is None else f", and that the pitch hint {pitch_px} px is right")
        )
    is_max = (power == ndimage.maximum_filter(power, size=3, mode="wrap")) & (power > 0.05 * pmax)
    iy, ix = np.nonzero(is_max)
    ks, ps = [], []
    for a, b in zip(iy, ix, strict=True):
        fy, fx = _peak_subbin(power, int(a), int(b))
        ks.append(((fx - n // 2) / n, (fy - n // 2) / n))
        ps.append(power[a, b])
    ks, ps = np.asarray(ks), np.asarray(ps)
    order = np.argsort(np.hypot(ks[:, 0], ks[:, 1]))
    return ks[order], ps[order], np.array([x0, y0], float), crop


def _choose_basis(ks, ps, lattice, name):
    """Fundamental reciprocal vectors (k1, k2) and the lattice kind."""
    strong = ps >= 0.2 * ps.max()
    k1 = ks[np.argmax(strong)]  # shortest strong peak: the fundamental
    n1 = np.linalg.norm(k1)
    best = None
    for k, p in zip(ks, ps, strict=True):
        nk = np.linalg.norm(k)
        sin = abs(k1[0] * k[1] - k1[1] * k[0]) / (n1 * nk)
        if sin < 0.5 or p < 0.2 * ps.max() or nk > 1.25 * n1:
            continue
        best = k if best is None or nk < np.linalg.norm(best) - 1e-9 else best
    if best is None:
        raise ValueError(
            f"{name}: the white image shows only one family of lenslet rows; "
            "the lattice needs two independent periodicities"
        )
    k2 = best if np.dot(k1, best) >= 0 else -best
    angle = math.degrees(math.acos(np.clip(np.dot(k1, k2) / (n1 * np.linalg.norm(k2)), -1, 1)))
    found = "rectangular" if abs(angle - 90) < 10 else "hexagonal" if abs(angle - 60) < 10 else None
    if found is None:
        raise ValueError(
            f"{name}: the lattice's reciprocal vectors are {angle:.1f}° apart; "
            "neither rectangular (90°) nor hexagonal (60°)"
        )
    if lattice != "auto" and lattice != found:
        raise ValueError(
            f"{name}: lattice={lattice!r} was requested but the white image shows a "
            f"{found} lattice (reciprocal vectors {angle:.1f}° apart)"
        )
    return k1, k2, found


def _lattice_vectors(a1, a2, kind):
    """Row step e_s (towards +column) and row spacing e_t (towards +row) from a real basis."""
    cands = [i * a1 + j * a2 for i in (-1, 0, 1) for j in (-1, 0, 1) if (i, j) != (0, 0)]
    lengths = np.array([np.linalg.norm(c) for c in cands])
    short = [c for c, n in zip(cands, lengths, strict=True) if n < 1.1 * lengths.min()]
    e_s = max(short, key=lambda c: c[0] / np.linalg.norm(c))
    if kind == "rectangular":
        rest = [c for c in short if abs(np.dot(c, e_s)) < 0.5 * np.dot(e_s, e_s)]
        return e_s, max(rest, key=lambda c: c[1] / np.linalg.norm(c))
    d = max(
        (c for c in short if np.dot(c, e_s) > 0 and abs(np.dot(c, e_s)) < 0.9 * np.dot(e_s, e_s)),
        key=lambda c: c[1],
    )
    return e_s, d - 0.5 * e_s


def coarse_lattice(white: NumArray, lattice: str, pitch_px: FloatLike | None, name: str):
    """(kind, origin (2,), basis (2, 2)) of a lattice point near the crop centre, px."""
    ks, ps, corner, crop = reciprocal_peaks(white, pitch_px, name)
    k1, k2, kind = _choose_basis(ks, ps, lattice, name)
    kmat = np.stack([k1, k2])
    amat = np.linalg.inv(kmat)  # columns: real basis with k_i · a_j = δ_ij
    e_s, e_t = _lattice_vectors(amat[:, 0], amat[:, 1], kind)
    # phase of the Fourier coefficients at k1, k2 about the crop centre → a lattice point
    n = crop.shape[0]
    win = np.hanning(n)
    centre = (n - 1) / 2
    yy, xx = np.mgrid[0:n, 0:n].astype(float)
    weighted = crop * np.outer(win, win)
    phases = [
        np.angle(
            np.sum(weighted * np.exp(-2j * np.pi * (k[0] * (xx - centre) + k[1] * (yy - centre))))
        )
        for k in (k1, k2)
    ]
    offset = amat @ (-np.asarray(phases) / (2 * np.pi))
    origin = corner + centre + offset
    return kind, origin, np.stack([e_s, e_t])


def index_lattice(kind: str, origin, basis, shape) -> tuple[np.ndarray, int, int]:
    """Shift the lattice origin so that lenslet (0, 0) is the first row's first lenslet whose
    centre is on the sensor, in the ``Lattice`` row-shift convention; returns (origin, n_s, n_t)."""
    h, w = shape
    inv = np.linalg.inv(basis)
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    st = (corners - origin) @ inv
    j = np.arange(math.floor(st[:, 1].min()) - 1, math.ceil(st[:, 1].max()) + 2)
    i = np.arange(math.floor(st[:, 0].min()) - 2, math.ceil(st[:, 0].max()) + 3)
    jj, ii = np.meshgrid(j, i, indexing="ij")
    sc = ii + (0.5 * np.mod(jj, 2) if kind == "hexagonal" else 0.0)
    px = origin + sc[..., None] * basis[0] + jj[..., None] * basis[1]
    on = (
        (px[..., 0] >= -0.5)
        & (px[..., 0] <= w - 0.5)
        & (px[..., 1] >= -0.5)
        & (px[..., 1] <= h - 0.5)
    )
    if on.sum() < 4:
        raise ValueError("fewer than 4 lenslet centres fall on the sensor")
    sc, tj = sc[on], jj[on]
    j0 = tj.min()
    t = tj - j0
    q = sc - (0.5 * np.mod(t, 2) - 0.25 if kind == "hexagonal" else 0.0)
    s0 = q.min()
    s = np.rint(q - s0).astype(int)
    return origin + s0 * basis[0] + j0 * basis[1], int(s.max()) + 1, int(t.max()) + 1
