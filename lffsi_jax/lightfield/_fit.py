"""``fit_grid``: white image (+ dark) → :class:`LensletGrid`.

1. Dark subtraction (negatives clipped) and a 3×3 median (hot/dead pixels); centres are
   measured on the image over its local mean (``_flat_field``: vignetting removed).
2. Coarse lattice (pitch, rotation, kind, a lattice point) from the Fourier spectrum (``_coarse``).
3. Jitted refinement, repeated ``rounds`` times: every microimage centre from the phases of the
   local Fourier components at the lattice's fundamentals (separable Hann window of two pitches
   by two rows, so neighbours and the mean level do not leak in; unbiased for sharp-edged discs,
   unlike a plain centroid), then a robust affine lattice fit (least squares with iterative
   4·MAD outlier rejection) to the fully lit lenslets surrounded by neighbours (``_fully_lit``:
   light against the median of its ±2-lenslet neighbourhood, with a tolerance that grows with
   the array's own per-lens brightness spread).
4. Validity: the microimage disc (radius pitch/2) lies on the sensor (0.5 px tolerance) and holds
   at least ``min_fill`` of the light of a typical (90th-percentile) lenslet. Status
   (``_status``): ok / dim / missing against the lenslet's neighbourhood, edge, dark.
5. Per-lenslet centres by point symmetry in each lenslet's own cell (``_symmetry``), then, for a
   hexagonal array, whose microimages touch and overlap their neighbours, by the joint disc
   model of each lenslet and its six neighbours (``_discs``); the grid's ``residual`` is that
   centre − the lattice model.

The grid's ``centers`` are the affine lattice model by default: exact for a precise microlens
array and unbiased for vignetted lenslets, whose measured centres are pulled by the cut. With
``per_lens=True`` valid, fully lit ``ok`` lenslets get their own (measured) centre instead.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float
from scipy import ndimage

from lffsi_jax._types import FloatLike
from lffsi_jax.lightfield._coarse import coarse_lattice, index_lattice
from lffsi_jax.lightfield._discs import disc_centres
from lffsi_jax.lightfield._grid import LATTICE_KINDS, STATUS, LensletGrid, _model, row_shift
from lffsi_jax.lightfield._sample import median3x3
from lffsi_jax.lightfield._status import lenslet_status, local_median
from lffsi_jax.lightfield._symmetry import symmetry_centres

_REJECT_STEPS = 5


@jax.jit
def _preprocess(white, dark):
    return jnp.maximum(median3x3(white - dark), 0.0)


def _flat_field(img, pitch):
    """``img`` over its local mean (Gaussian of σ = 2 pitches, normalised at the borders; the
    lattice's ripple is gone at that scale): a vignetting gradient across a microimage would
    pull its measured centre towards the bright side (2e-4 of the pitch on a white falling to
    40 % in the corners). Zero where the local mean is below 2 % of its maximum. The mean is
    computed on ⌊pitch/2⌋-px block means and interpolated back (it is smooth at that scale)."""
    a = np.asarray(img, np.float32)
    h, w = a.shape
    f = max(1, int(pitch // 2))
    hb, wb = -(-h // f), -(-w // f)
    pad = np.zeros((hb * f, wb * f), np.float32)
    pad[:h, :w] = a
    cover = np.zeros_like(pad)
    cover[:h, :w] = 1.0
    blocks = [x.reshape(hb, f, wb, f).sum((1, 3)) for x in (pad, cover)]
    sm = [ndimage.gaussian_filter(x, 2.0 * pitch / f, mode="constant") for x in blocks]
    small = sm[0] / np.maximum(sm[1], 1e-12)
    rows = (np.arange(h) + 0.5) / f - 0.5  # pixel centres in block coordinates
    cols = (np.arange(w) + 0.5) / f - 0.5
    mean = ndimage.map_coordinates(
        small, np.meshgrid(rows, cols, indexing="ij"), order=1, mode="nearest"
    )
    lit = mean > 0.02 * mean.max()
    return jnp.asarray(np.where(lit, a / np.where(lit, mean, 1.0), 0.0), jnp.float32)


_FIT_CUT = 0.05  # lattice-fit lenslets: light ≥ (1 − this) × their neighbourhood's median …
_FIT_SIGMAS = 3.0  # … or ≥ 1 − this × the robust σ of light / median over the array, if wider

# reciprocal lattice vectors in lattice units (k·q, q = (s_c, t_c)): the first three shells
_HARMONICS = {
    "rectangular": ((1.0, 0.0), (0.0, 1.0), (1.0, 1.0), (1.0, -1.0), (2.0, 0.0), (0.0, 2.0)),
    "hexagonal": (
        (1.0, -0.5),
        (0.0, 1.0),
        (1.0, 0.5),
        (1.0, 1.5),
        (1.0, -1.5),
        (2.0, 0.0),
        (2.0, -1.0),
        (0.0, 2.0),
        (2.0, 1.0),
    ),
}

_FUNDAMENTAL = {
    k: np.asarray(
        [1.0 if i < (2 if k == "rectangular" else 3) else 0.0 for i in range(len(v))], np.float32
    )
    for k, v in _HARMONICS.items()
}


def _patches(img, base, hx, hy):
    """Pixel values of (2hy+1)×(2hx+1) patches about integer pixels ``base`` (n, 2); 0 off image."""
    oy, ox = jnp.meshgrid(jnp.arange(-hy, hy + 1), jnp.arange(-hx, hx + 1), indexing="ij")
    cols = base[:, 0, None, None] + ox[None]
    rows = base[:, 1, None, None] + oy[None]
    hh, ww = img.shape
    inside = (cols >= 0) & (cols < ww) & (rows >= 0) & (rows < hh)
    vals = img[jnp.clip(rows, 0, hh - 1), jnp.clip(cols, 0, ww - 1)]
    return jnp.where(inside, vals, 0.0), ox.astype(jnp.float32), oy.astype(jnp.float32)


def _measure_row(img, flat, centres, basis, kind, hx, hy):
    """Lock-in estimate of one row of microimage centres (centres (n, 2), px) from the
    flat-fielded image ``flat``, and their disc light in ``img``.

    In lattice units q = (x − c)·basis⁻¹ the white image is periodic with reciprocal vectors
    k₁, k₂. The phases of its Fourier coefficients at k₁, k₂ under a separable Hann window of
    2 pitches × 2 rows about the predicted centre c give the offset δq of the nearest lattice
    point, k_m·δq = −arg F_m / 2π. That window's transform vanishes at every other reciprocal
    lattice point (and at 0), so neighbours and the mean level do not leak into the phase,
    and all pixels of the window contribute (no pixel-locking of a centroid on a sharp disc).
    """
    base = jnp.round(centres).astype(jnp.int32)
    vals, ox, oy = _patches(img, base, hx, hy)
    fvals = _patches(flat, base, hx, hy)[0]
    binv = jnp.linalg.inv(basis)
    rx = ox[None] - (centres - base)[:, 0, None, None]
    ry = oy[None] - (centres - base)[:, 1, None, None]
    qs = rx * binv[0, 0] + ry * binv[1, 0]
    qt = rx * binv[0, 1] + ry * binv[1, 1]
    win = (
        jnp.where(jnp.abs(qs) < 1.0, jnp.cos(0.5 * jnp.pi * qs) ** 2, 0.0)
        * jnp.where(jnp.abs(qt) < 1.0, jnp.cos(0.5 * jnp.pi * qt) ** 2, 0.0)
    ) * fvals
    ks = jnp.asarray(_HARMONICS[kind], jnp.float32)  # (m, 2)
    theta = (
        2.0
        * jnp.pi
        * (ks[:, 0, None, None, None] * qs[None] + ks[:, 1, None, None, None] * qt[None])
    )
    re = jnp.sum(win[None] * jnp.cos(theta), axis=(2, 3)).T  # (n, m)
    im = -jnp.sum(win[None] * jnp.sin(theta), axis=(2, 3)).T
    b = -jnp.arctan2(im, re) / (2.0 * jnp.pi)  # k_m·δq mod 1
    wt = re * re + im * im  # phase variance ∝ 1/|F|²

    def solve(b, wt):
        num = jnp.einsum("nm,mi->ni", wt * b, ks)
        den = jnp.einsum("nm,mi,mj->nij", wt, ks, ks) + 1e-12 * jnp.eye(2)[None]
        return jnp.linalg.solve(den, num[..., None])[..., 0]

    fund = _FUNDAMENTAL[kind][None]
    dq0 = solve(b, wt * fund)
    # unwrap each harmonic's phase about the fundamentals' estimate; the microimage's transform
    # may be negative at a harmonic (a disc's is at 2|k₁|), so those count modulo 1/2
    pred = dq0 @ ks.T
    r = b - pred
    r = jnp.where(fund > 0, r - jnp.round(r), r - 0.5 * jnp.round(2.0 * r))
    dq = solve(pred + r, wt)
    pitch = jnp.linalg.norm(basis[0])
    shift = dq @ basis  # photometry about the measured centre (a jittered lenslet is off the model)
    rx, ry = rx - shift[:, 0, None, None], ry - shift[:, 1, None, None]
    r2 = rx * rx + ry * ry
    inner = jnp.sum(jnp.where(r2 <= (0.3 * pitch) ** 2, vals, 0.0), axis=(1, 2))
    light = jnp.sum(jnp.where(r2 <= (0.5 * pitch) ** 2, vals, 0.0), axis=(1, 2))
    # smooth (cos²) disc window: its sum changes only to second order with a residual offset
    taper = jnp.cos(jnp.pi * jnp.sqrt(r2) / pitch) ** 2
    smooth = jnp.sum(jnp.where(r2 <= (0.5 * pitch) ** 2, taper, 0.0) * vals, axis=(1, 2))
    ring = (light - inner) / jnp.maximum(inner, 1e-12)
    return centres + shift, jnp.stack([light, ring, smooth], -1)


def _masked_median(x, mask):
    return jnp.nanmedian(jnp.where(mask, x, jnp.nan))


def _fully_lit(smooth, valid):
    """Lenslets whose (tapered) light is not cut: ``smooth`` (n_t, n_s) ≥ (1 − tol) × the median
    of the ``valid`` lenslets within ±2 lenslets. A cut microimage (vignetting edge) biases the
    lock-in phase; a lens that is uniformly dimmer does not. Real arrays vary several per cent
    from lens to lens (transmission), so ``tol`` is the larger of ``_FIT_CUT`` and
    ``_FIT_SIGMAS`` × the robust σ (1.4826 MAD) of light / neighbourhood median over the array:
    a fixed fraction of the brightest neighbour (the rule before) kept no lens at a 5 % spread."""
    rel = smooth / local_median(smooth, valid)
    med = _masked_median(rel, valid)
    spread = 1.4826 * _masked_median(jnp.abs(rel - med), valid)
    tol = jnp.maximum(_FIT_CUT, _FIT_SIGMAS * spread)
    return valid & (rel >= 1.0 - tol)


def _affine_fit(st, xy, mask):
    """Robust least squares xy ≈ origin + st @ basis over ``mask``.

    Returns (origin, basis, inliers)."""
    w0 = mask.astype(jnp.float32)

    def solve(w):
        sw = jnp.maximum(jnp.sum(w), 1.0)
        mean_st = jnp.sum(st * w[:, None], 0) / sw
        mean_xy = jnp.sum(xy * w[:, None], 0) / sw
        a = st - mean_st[None]
        b = xy - mean_xy[None]
        ata = (a * w[:, None]).T @ a + 1e-6 * jnp.eye(2)
        basis = jnp.linalg.solve(ata, (a * w[:, None]).T @ b)
        return mean_xy - mean_st @ basis, basis

    def step(_, w):
        origin, basis = solve(w)
        r = jnp.linalg.norm(xy - st @ basis - origin[None], axis=-1)
        scale = 1.4826 * _masked_median(r, w > 0)
        return (mask & (r <= jnp.maximum(4.0 * scale, 0.05))).astype(jnp.float32)

    w = jax.lax.fori_loop(0, _REJECT_STEPS, step, w0)
    origin, basis = solve(w)
    return origin, basis, w > 0


def _all_neighbours(mask, kind):
    """True where every lattice neighbour of a lenslet exists and is in ``mask``."""
    p = jnp.pad(mask, 1, constant_values=False)
    n_t, n_s = mask.shape
    sh = lambda dt, ds: p[1 + dt : 1 + dt + n_t, 1 + ds : 1 + ds + n_s]  # noqa: E731
    out = mask & sh(0, -1) & sh(0, 1)
    if kind == "rectangular":
        return out & sh(-1, 0) & sh(1, 0)
    odd = (jnp.arange(n_t) % 2 == 1)[:, None]  # odd rows sit half a pitch right of even rows
    up = jnp.where(odd, sh(-1, 0) & sh(-1, 1), sh(-1, -1) & sh(-1, 0))
    down = jnp.where(odd, sh(1, 0) & sh(1, 1), sh(1, -1) & sh(1, 0))
    return out & up & down


@partial(jax.jit, static_argnames=("kind", "n_s", "n_t", "hx", "hy", "rounds"))
def _refine(img, flat, origin, basis, min_fill, *, kind, n_s, n_t, hx, hy, rounds):
    hh, ww = img.shape
    t, s = jnp.meshgrid(
        jnp.arange(n_t, dtype=jnp.float32), jnp.arange(n_s, dtype=jnp.float32), indexing="ij"
    )
    st = jnp.stack([s + row_shift(kind, t), t], axis=-1).reshape(-1, 2)

    def one_round(carry, _):
        origin, basis = carry[:2]
        pitch = jnp.linalg.norm(basis[0])
        model = _model(kind, origin, basis, n_s, n_t)
        meas, photo = jax.lax.map(lambda c: _measure_row(img, flat, c, basis, kind, hx, hy), model)
        light, ring, smooth = photo[..., 0], photo[..., 1], photo[..., 2]
        r = 0.5 * pitch + 0.5
        inside = (
            (model[..., 0] - r >= -0.5 - 0.5)
            & (model[..., 0] + r <= ww - 0.5 + 0.5)
            & (model[..., 1] - r >= -0.5 - 0.5)
            & (model[..., 1] + r <= hh - 0.5 + 0.5)
        )
        ref = jnp.nanpercentile(jnp.where(inside, light, jnp.nan), 90.0)
        valid = inside & (light >= min_fill * ref)
        # lenslets next to an invalid one see a lopsided neighbourhood: measure, don't fit
        # and vignetted ones (cut microimages) bias the phase: fit only fully lit lenslets (light
        # against the neighbourhood's median, so a smooth natural fall-off keeps them while a
        # vignetting edge does not, and a per-lens brightness spread widens the tolerance)
        lit = _fully_lit(smooth, valid) & (ring > 0)
        core = lit & _all_neighbours(lit, kind)
        origin, basis, inl = _affine_fit(st, meas.reshape(-1, 2), core.reshape(-1))
        status = lenslet_status(light, inside, min_fill * ref)
        return (origin, basis, meas, valid, inl.reshape(n_t, n_s), lit, status), None

    none = jnp.zeros((n_t, n_s), bool)
    init = (
        origin,
        basis,
        jnp.zeros((n_t, n_s, 2)),
        none,
        none,
        none,
        jnp.zeros((n_t, n_s), jnp.int8),
    )
    (origin, basis, meas, valid, inl, lit, status), _ = jax.lax.scan(
        one_round, init, None, length=rounds
    )
    model = _model(kind, origin, basis, n_s, n_t)
    return origin, basis, model, meas, valid, inl, lit, status


def fit_grid(
    white: Float[ArrayLike, "H W"],
    dark: Float[ArrayLike, "_H _W"] | None = None,  # shape validated, with a message
    *,
    lattice: str = "auto",
    pitch_px: FloatLike | None = None,
    min_fill: FloatLike = 0.5,
    per_lens: bool = False,
    rounds: int = 3,
    name: str = "white image",
) -> LensletGrid:
    """Fit the lenslet grid to a white (flat-field) image.

    Args:
        white: white image (any numeric dtype), px.
        dark: dark image of the same shape, subtracted first.
        lattice: ``"auto"``, ``"rectangular"`` or ``"hexagonal"``.
        pitch_px: expected microimage pitch (restricts the spectral search to 0.75–1.3× of it).
        min_fill: a valid lenslet's disc holds at least this fraction of a typical lenslet's light.
        per_lens: return each valid, fully lit ``ok`` lenslet's own centre (point symmetry;
            hexagonal: the joint disc model) instead of the lattice model's.
        rounds: measure–fit rounds.
        name: what to call the image in error messages (e.g. its file name).

    Returns:
        the grid; lenslet (0, 0) is the first lenslet whose centre lies on the sensor, rows follow
        the ``optics.Lattice`` convention (for a hexagonal array, odd rows sit half a pitch right).

    Raises:
        ValueError: wrong shapes, or an image that shows no lattice (the message says why).
    """
    if lattice not in ("auto", *LATTICE_KINDS):
        raise ValueError(f"lattice must be 'auto', 'rectangular' or 'hexagonal', got {lattice!r}")
    white = np.asarray(white, dtype=np.float32)
    if white.ndim != 2:
        raise ValueError(f"{name}: expected a 2D image, got shape {white.shape}")
    dark = np.zeros_like(white) if dark is None else np.asarray(dark, dtype=np.float32)
    if dark.shape != white.shape:
        raise ValueError(f"dark image shape {dark.shape} differs from the {name}'s {white.shape}")
    bad = int(np.sum(~np.isfinite(white)) + np.sum(~np.isfinite(dark)))
    if bad:
        raise ValueError(
            f"{name}: {bad} pixels of the white/dark images are NaN or infinite; "
            "replace them (e.g. by the dark level) before fitting the grid"
        )
    above = float(np.mean(white > dark))
    if above < 0.05:
        raise ValueError(
            f"{name}: only {100 * above:.1f} % of its pixels are brighter than the "
            "dark frame; check that the white and dark images are not swapped and "
            "that the white image is exposed"
        )
    if pitch_px is not None and not pitch_px > 2:
        raise ValueError(f"pitch_px must be > 2 px, got {pitch_px}")
    rough = np.asarray(median3x3(jnp.asarray(white - dark)))
    kind, origin, basis = coarse_lattice(rough, lattice, pitch_px, name)
    pitch = float(np.linalg.norm(basis[0]))
    if not 3.0 <= pitch <= min(white.shape) / 3:
        raise ValueError(
            f"{name}: the lattice pitch found ({pitch:.2f} px) is implausible for a "
            f"{white.shape[1]}×{white.shape[0]} image; give pitch_px"
        )
    origin, n_s, n_t = index_lattice(kind, origin, basis, white.shape)
    img = _preprocess(jnp.asarray(white), jnp.asarray(dark))
    hx = math.ceil(abs(basis[0, 0]) + abs(basis[1, 0]) + 0.05 * pitch) + 1  # patch ⊇ window
    hy = math.ceil(abs(basis[0, 1]) + abs(basis[1, 1]) + 0.05 * pitch) + 1
    flat = _flat_field(img, pitch)
    origin, basis, model, _, valid, inl, lit, status = _refine(
        img,
        flat,
        jnp.asarray(origin, jnp.float32),
        jnp.asarray(basis, jnp.float32),
        jnp.float32(min_fill),
        kind=kind,
        n_s=n_s,
        n_t=n_t,
        hx=hx,
        hy=hy,
        rounds=int(rounds),
    )
    n_in = int(jnp.sum(inl))
    if n_in < 6:
        raise ValueError(
            f"{name}: only {n_in} fully lit lenslets with lit neighbours could be measured "
            f"({int(jnp.sum(valid))} of {n_s}×{n_t} are lit); the lattice fit needs ≥ 6. Check "
            "the dark frame and the exposure, give pitch_px, or use a larger crop of the white "
            "image"
        )
    e_s = float(np.linalg.norm(basis[0]))
    # the window is the lenslet's own cell: half the nearest-neighbour distance (a hexagonal
    # row spacing is √3/2 of it: a window of half a row spacing stops short of the microimage's
    # top and bottom; the pixel phase then biased y by ±0.2 px: RESULTS.md, "Calibration
    # column, third pass")
    rows = abs(float(np.linalg.det(basis))) / e_s
    cell = 0.5 * (e_s if kind == "hexagonal" else min(e_s, rows))
    meas = symmetry_centres(flat, model, cell)
    if kind == "hexagonal":  # the overlaps of neighbouring discs bias the symmetry (``_discs``)
        bare = _flat_field(jnp.maximum(jnp.asarray(white - dark), 0.0), pitch)  # no median
        meas = disc_centres(bare, meas, valid & lit, e_s)[0]
    residual = jnp.where(valid[..., None], meas - model, 0.0)
    own = valid & lit & (status == STATUS.index("ok"))
    centers = jnp.where(own[..., None], meas, model) if per_lens else model
    return LensletGrid(kind, white.shape, origin, basis, centers, valid, residual, status)
