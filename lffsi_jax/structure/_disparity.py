"""Disparities between the centre perspective and every other perspective (paper §4.1.1).

1. Multigrid window-deformation PIV of the reference view against all K other views in one
   batched call (``correlate.piv_stack``: normalised correlation, Blackman weighting, 2D
   Gaussian subpixel fit, median test between passes).
2. One final pass per view with the *reference held fixed* (only the other view is deformed by
   the predictor): the measured displacement is then that of the reference point at the window
   centre, so that the positions in all views form one bundle of the same object point (the
   symmetric passes attribute it to the midpoint, which differs from view to view). This pass
   also measures the peak-ratio SNR with an exclusion box matched to the speckle size
   (``snr_exclusion``; the 2-px box of the PIV passes lies on the flank of a 5–9 px speckle's
   correlation peak, which caps the ratio near 2).
3. Border masking in that pass: near the view border the match of a reference window lies
   partly outside the view (disparities reach ±5 lenslets at |uv| = 5 on 16-px windows); the
   deformation clamps those samples to the edge, and the repeated edge pixels bias the peak
   towards the predictor by a share that grows with the disparity, i.e. with |uv| — a
   per-window *scale* error of the bundle (Fig. 4 at +20 mm, all windows: per-window slope std
   0.0058 → 0.0044, the interior windows' level). Those pixels are removed from both windows.
   So are those outside ``box``, the view pixels that lenslets hanging off the sensor darken
   (``_coverage``: held constant there, the same in every view, they pulled the windows beside
   them towards zero disparity).
4. Where a disparity is located (``locate="centroid"``). A window's correlation peak is the
   displacement of its *texture*, not of its centre: to first order the residual displacement
   (true − predictor) at the information centroid x̄ = Σ w²|∇I|² x / Σ w²|∇I|² of the
   reference window (w the correlation weighting). So the measured disparity is the
   predictor read at x̄ plus the peak shift, assigned to the point seen at x̄. Reading the
   predictor at the window centre instead leaves an error ∇(predictor error)·(x̄ − c): with
   the sparse 5–9 px speckles of the paper x̄ lies up to 5 px off centre, and the predictor's
   grid-scale error is not removed (Fig. 4, 45° plate at the focal plane: depth error std
   0.72 → 0.28 microlenses; 30°: 0.26 → 0.21). Moving only the point to x̄ while reading the
   predictor at the centre doubles the error of tilted plates instead (session-3 note): the
   disparity gradient times the offset.
5. Texture. The peak-ratio SNR does not see a window whose only texture is a speckle edge in
   a corner (a clean single peak, SNR ≫ 4) but whose displacement is poorly constrained
   across the edge; the smallest eigenvalue of the weighted structure tensor does
   (``texture``; the "sum of squared subset intensity gradients" of DIC, Pan et al. 2008,
   per direction). ``bundle_points`` drops windows below ``BundleConfig.min_texture``.
6. How the final pass moves the view (``predictor``). ``"field"``: by the predictor field
   interpolated (Keys cubic) between the window centres, so a window's pixels move with its
   neighbours' predictors too; where one of them is off (a textureless patch, a peak lost in
   an earlier pass: 1–2.6 px along s in the outer views of a noise-free hexagonal plate) the
   window's content is deformed non-uniformly and its peak takes a share of that error.
   ``"affine"``: each window of the view moves by its own affine map, its predictor read at
   its located point plus one gradient per view: the median over the windows of the minmod
   differences to the neighbours (the smaller where the two agree in sign, else 0), so wrong
   neighbours enter neither. The measured disparity is that predictor plus the peak shift;
   a gradient error only widens the peak (to first order the peak measures the residual at
   the information centroid). A translation alone widens the peak of tilted plates (45°:
   depth std 0.23 → 0.31 microlenses), per-window minmod gradients take up the outliers
   again (0°: 0.17 against 0.11). Hexagonal plates: RESULTS.md, "Hexagonal surfaces, fifth
   pass".

Units: view pixels (array order row, col) inside, microlens units (s, t) outside.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import ArrayLike, Bool, Float

from lffsi_jax._devices import device_map
from lffsi_jax._types import FloatLike
from lffsi_jax.correlate import (
    batch_invariant,
    correlate_windows,
    deform_pair,
    extract_windows,
    find_peaks,
    interp_matrix,
    pair_overlap,
    piv_stack,
    resample,
    unbias_overlap,
    warp,
    window_grid,
    window_weights,
)
from lffsi_jax.structure._coverage import box_bounds, hold_box
from lffsi_jax.structure._sweep import fill_outside, slope_sweep


class Disparities(NamedTuple):
    """Per window (n = number of windows, K views besides the reference).

    st: (n, 2) where each window's disparities are located in the reference view (its
        information centroid or its centre, see ``measure_disparities(locate=)``), continuous
        lenslet coords (s, t).
    disparity: (n, K, 2) (Δs, Δt) from the reference to each view, microlens units; NaN where
        the peak was invalid.
    snr: (n, K) peak ratio of the final pass (0 where invalid, inf where no second peak).
    strength: (n, K) normalised correlation peak height.
    valid: (n, K) the final peak was valid (interior, finite, positive).
    texture: (n,) texture of the reference window, ~1 typical, 0 none (``window_information``).
    counts: the window grid shape (rows, cols), static.
    """

    st: Float[ArrayLike, "n 2"]
    disparity: Float[ArrayLike, "n K 2"]
    snr: Float[ArrayLike, "n K"]
    strength: Float[ArrayLike, "n K"]
    valid: Bool[ArrayLike, "n K"]
    texture: Float[ArrayLike, " n"]
    counts: tuple


def window_information(ref: Float[ArrayLike, "T S"], grid, weighting: str | None):
    """Information centroid and texture of every window of ``ref`` (module doc, 4., 5.).

    With the per-pixel weights W = w² (w: the correlation weighting) and central-difference
    gradients g = ∇I of the reference:
    centroid: (R, C, 2) view px (row, col), Σ W |g|² x / Σ W |g|² (the centre where a window
        has no texture);
    texture: (R, C) smallest eigenvalue of the structure tensor Σ W g gᵀ, relative to that of
        a window of the frame's mean gradient energy (Σ W · ½ mean |g|²): about 1 for
        windows of typical texture, 0 for textureless windows and for windows whose only
        texture is an edge (displacement along it is unmeasured).
    """
    gy, gx = jnp.gradient(ref.astype(jnp.float32))
    finite = jnp.isfinite(gy) & jnp.isfinite(
        gx
    )  # NaN pixels (e.g. unlit lenslets) carry no texture
    gy, gx = jnp.where(finite, gy, 0.0), jnp.where(finite, gx, 0.0)
    w = window_weights(grid.window, weighting)
    w2 = (jnp.ones(grid.window, jnp.float32) if w is None else jnp.asarray(w) ** 2)[None, None]
    wy, wx = extract_windows(gy, grid) * jnp.sqrt(w2), extract_windows(gx, grid) * jnp.sqrt(w2)
    jyy, jxx, jxy = (jnp.sum(a * b, axis=(-2, -1)) for a, b in ((wy, wy), (wx, wx), (wy, wx)))
    total = jyy + jxx
    offs = []
    for k in range(2):
        n = grid.window[k]
        o = jnp.arange(n, dtype=jnp.float32) - (n - 1) / 2.0
        o = o[None, None, :, None] if k == 0 else o[None, None, None, :]
        offs.append(
            jnp.sum((wy * wy + wx * wx) * o, axis=(-2, -1)) / jnp.where(total > 0, total, 1.0)
        )
    pos = jnp.asarray(grid.positions(), jnp.float32)
    centroid = pos + jnp.where((total > 0)[..., None], jnp.stack(offs, -1), 0.0)
    lam_min = 0.5 * total - jnp.sqrt(0.25 * (jxx - jyy) ** 2 + jxy**2)
    typical = jnp.sum(w2) * 0.5 * jnp.sum(gy * gy + gx * gx) / jnp.maximum(jnp.sum(finite), 1)
    texture = jnp.where(
        typical > 0, jnp.maximum(lam_min, 0.0) / jnp.where(typical > 0, typical, 1.0), 0.0
    )
    return centroid, texture


def _at(field, points):
    """Bilinear sample of a per-pixel (T, S, 2) field at (R, C, 2) points (row, col),
    edge-clamped."""
    coords = jnp.moveaxis(points, -1, 0)
    return jnp.stack([warp(field[..., k], coords, 1) for k in range(field.shape[-1])], -1)


def _minmod_gradient(disp, step):
    """Per window, d disp / d(row, col) (R, C, 2, 2): of the one-sided differences to the two
    neighbours along each axis, the smaller one where they agree in sign, else 0 (an outlier
    neighbour does not enter); the end windows use their one neighbour."""
    out = []
    for k in range(2):
        d = jnp.moveaxis(disp, k, 0)
        if d.shape[0] < 2:
            out.append(jnp.zeros_like(disp))
            continue
        fwd = jnp.concatenate([d[1:] - d[:-1], d[-1:] - d[-2:-1]], 0) / step[k]
        bwd = jnp.concatenate([d[1:2] - d[:1], d[1:] - d[:-1]], 0) / step[k]
        g = jnp.where(fwd * bwd > 0, jnp.sign(fwd) * jnp.minimum(jnp.abs(fwd), jnp.abs(bwd)), 0.0)
        out.append(jnp.moveaxis(g, 0, k))
    return jnp.stack(out, -1)


def _affine_windows(ref, view, shift, gradient, at, grid, order, box=None):
    """Reference windows, and each window of ``view`` sampled (B-spline of ``order``) at its
    pixels x + ``shift`` + ``gradient`` · (x − ``at``), with its own shift (R, C, 2), gradient
    (R, C, 2, 2) and point ``at`` (R, C, 2), px: (wa, wb, inside), (R, C, wy, wx) each;
    inside: the view sample lies within the view (and, given ``box``, it and the reference
    pixel within the box)."""
    o = np.asarray(grid.origins(), np.float32).reshape(*grid.counts, 2)
    full = (*grid.counts, *grid.window)
    pix = [
        jnp.broadcast_to(
            o[..., k, None, None]
            + np.arange(grid.window[k], dtype=np.float32).reshape((-1, 1) if k == 0 else (1, -1)),
            full,
        )
        for k in range(2)
    ]
    coords = []
    for k in range(2):
        c = pix[k] + shift[..., k, None, None]
        for j in range(2):
            c = c + gradient[..., k, j, None, None] * (pix[j] - at[..., j, None, None])
        coords.append(c)
    coords = jnp.stack(coords, 0)
    if box is None:
        inside = jnp.all(
            (coords >= 0.0)
            & (coords <= jnp.asarray(ref.shape, jnp.float32)[:, None, None, None, None] - 1.0),
            0,
        )
    else:
        lo, hi = (b[:, None, None, None, None] for b in box_bounds(ref.shape, box))
        px = jnp.stack(pix, 0)
        inside = jnp.all((coords >= lo) & (coords <= hi) & (px >= lo) & (px <= hi), 0)
    return extract_windows(ref, grid), warp(view, coords, order), inside


def _final_pass(
    ref,
    view,
    disp,
    grid,
    *,
    order,
    weighting,
    subpixel,
    exclusion,
    unbias,
    mask_outside,
    min_inside,
    at=None,
    predictor="field",
    box=None,
):
    """Deform ``view`` only, by the predictor ``disp`` (grid, px), and re-correlate.

    at: (R, C, 2) px positions where the predictor is read and the result located
    (``window_information``); None: the window centres (= ``disp`` itself).

    mask_outside: pixels whose deformed sample lies outside ``view`` (the border is clamped,
    so they repeat the edge) are removed from both windows of the pair (``fill_outside``);
    windows with less than ``min_inside`` of their pixels inside are flagged invalid. ``box``
    ((r0, r1), (c0, c1)): the covered view pixels (``_coverage.view_box``); reference pixels
    and view samples outside it count as outside.
    """
    to_px = [interp_matrix(grid.centres(k), np.arange(grid.shape[k]), 3) for k in range(2)]
    d_px = resample(disp, to_px)
    base = disp if at is None else _at(d_px, at)
    if predictor == "affine":
        pos = jnp.asarray(grid.positions(), jnp.float32) if at is None else at
        grad = jnp.median(_minmod_gradient(disp, grid.step).reshape(-1, 2, 2), 0)
        grad = jnp.broadcast_to(grad, (*grid.counts, 2, 2))
        wa, wb, win_in = _affine_windows(ref, view, base, grad, pos, grid, order, box)
    else:
        a, b = deform_pair(ref, view, d_px, order=order, symmetric=False)
        wa, wb = extract_windows(a, grid), extract_windows(b, grid)
        inside = jnp.ones(ref.shape, bool)
        lo, hi = box_bounds(ref.shape, box)
        for k in range(2):
            x0 = lax.broadcasted_iota(jnp.float32, ref.shape, k)
            x = x0 + d_px[..., k]
            inside = inside & (x >= lo[k]) & (x <= hi[k])
            if box is not None:
                inside = inside & (x0 >= lo[k]) & (x0 <= hi[k])
        win_in = extract_windows(inside.astype(jnp.float32), grid) > 0.5
    inside_frac = jnp.ones(grid.counts, jnp.float32)
    if mask_outside:
        wa, wb = fill_outside(wa, win_in), fill_outside(wb, win_in)
        inside_frac = jnp.mean(win_in, axis=(-2, -1))
    overlap = unbias_overlap(pair_overlap(grid.window, weighting), unbias)
    ov = () if overlap is None else (jnp.asarray(overlap, jnp.float32),)

    @batch_invariant  # the same bits for every batch_size (correlate._gridcorr)
    def peaks(wa, wb, *ov):
        corr = correlate_windows(wa, wb, weighting=weighting)
        return find_peaks(
            corr, subpixel=subpixel, exclusion=exclusion, overlap=ov[0] if ov else None
        )

    pk = peaks(wa, wb, *ov)
    return base + pk.shift, pk.snr, pk.strength, pk.valid & (inside_frac >= min_inside)


def measure_disparities(
    reference: Float[ArrayLike, "T S"],
    views: Float[ArrayLike, "K T S"],
    *,
    windows: tuple = (64, 32, 32),
    overlaps: tuple = (32, 16, 16),
    resample_s: int = 1,
    weighting: str | None = "blackman",
    subpixel: str = "gauss9",
    snr_exclusion: int = 4,
    order: int = 3,
    unbias: bool | Bool[ArrayLike, ""] = True,
    final_passes: int = 1,
    locate: str = "centroid",
    mask_outside: bool = True,
    min_inside: FloatLike = 0.5,
    batch_size: int | None = None,
    uv: Float[ArrayLike, "K 2"] | None = None,
    aspect: FloatLike = 1.0,
    predictor: str = "field",
    box: tuple | None = None,
) -> Disparities:
    """Disparity of every window of ``reference`` in each of ``views`` (see module doc).

    Args:
        reference: centre perspective (u = v = 0), (T, S) view pixels.
        views: the other K perspectives, same shape.
        windows, overlaps: per-pass window sizes and overlaps, view px (paper: [64, 32, 32]
            and [32, 16, 16] on 942×628 views).
        resample_s: view samples per lenslet along s (``perspective_views(resample=)``).
        weighting, subpixel: correlation weighting and subpixel estimator (see ``correlate``).
        snr_exclusion: half-width (px) of the box around the main peak excluded when searching
            the second peak; about the speckle radius in view pixels.
        order: B-spline order of the final pass's deformation (1, 3 or 5).
        unbias: divide the window-overlap factor out of every peak fit (``correlate.piv``); a
            bool chooses the program, a bool array is traced (one program for both).
        final_passes: reference-fixed passes (each re-deforms by the previous result; with
            ``locate="centroid"`` only the last one reads the predictor at the centroids).
        locate: ``"centroid"``: each window's disparities belong to the point seen at its
            information centroid (module doc, 4.); ``"centre"``: to the window centre (what a
            subset method measuring at the centre, e.g. IC-GN, starts from).
        mask_outside: in the final pass, drop from both windows the pixels whose match lies
            outside the view (see module doc, 3.); min_inside: the smallest share of a
            window's pixels that must remain, else its disparity is flagged invalid.
        batch_size: views processed at once (``lax.map``), to bound memory; None: all. The
            results do not depend on it (the correlations run per view, ``batch_invariant``).
        uv, aspect: where the views look from (K, 2) px, and the lattice row spacing / pitch:
            given ``uv``, the first pass starts from the predictor of a sweep of the disparity
            slope over all views (``_sweep.slope_sweep``); None: from zero displacement.
        predictor: how the final pass moves the view, ``"field"`` (the interpolated predictor
            field) or ``"affine"`` (each window by its own affine predictor; module doc, 6.).
        box: ((r0, r1), (c0, c1)) the view pixels the sensor covers in every view
            (``_coverage.view_box``); outside it the views are held at the nearest pixel inside
            (no texture) and the final pass treats it as outside the view; None: all of it.
    """
    if views.ndim != 3 or views.shape[1:] != reference.shape:
        raise ValueError(
            f"views must be (K, *reference.shape) = (K, {reference.shape}), got {views.shape}"
        )
    ref = reference.astype(jnp.float32)
    stack = views.astype(jnp.float32)
    if box is not None:
        ref, stack = hold_box(ref, box), hold_box(stack, box)
    if final_passes < 1:
        raise ValueError(f"final_passes must be >= 1, got {final_passes}")
    if predictor not in ("field", "affine"):
        raise ValueError(f"predictor must be 'field' or 'affine', got {predictor!r}")
    if locate not in ("centroid", "centre"):
        raise ValueError(f"locate must be 'centroid' or 'centre', got {locate!r}")
    opts = dict(weighting=weighting, subpixel=subpixel, exclusion=snr_exclusion, unbias=unbias)
    first = None
    if uv is not None:
        grid0 = window_grid(ref.shape, windows[0], overlaps[0])
        first = slope_sweep(
            ref, stack, uv, grid0, aspect=aspect, resample_s=resample_s, weighting=weighting
        )
    grid = window_grid(ref.shape, windows[-1], overlaps[-1])
    k = stack.shape[0]
    centroid, texture = window_information(ref, grid, weighting)
    at = centroid if locate == "centroid" else None
    traced_unbias = not isinstance(unbias, bool | np.bool_)
    # Arrays every view reads, passed explicitly (batch_invariant takes no closed-over arrays).
    consts = [ref, jnp.asarray(min_inside, jnp.float32)]
    consts += [centroid] if at is not None else []
    consts += [jnp.asarray(unbias, bool)] if traced_unbias else []

    @batch_invariant  # one view at a time under any vmap: the same bits for every batch_size
    def one_view(view, first_k, ref, min_in, *rest):
        rest = list(rest)
        at_k = rest.pop(0) if at is not None else None
        o = dict(opts, unbias=rest.pop(0)) if traced_unbias else opts
        d = piv_stack(
            ref,
            view[None],
            tuple(windows),
            tuple(overlaps),
            predictor=None if first is None else first_k[None],
            **o,
        ).displacement[0]
        for i in range(final_passes):
            d_new, snr, strength, valid = _final_pass(
                ref,
                view,
                d,
                grid,
                order=order,
                mask_outside=mask_outside,
                min_inside=min_in,
                at=at_k if i == final_passes - 1 else None,
                predictor=predictor,
                box=box,
                **o,
            )
            d = jnp.where(valid[..., None], d_new, d)
        return d_new, snr, strength, valid

    firsts = jnp.zeros((k,), jnp.float32) if first is None else first
    disp, snr, strength, valid = device_map(  # the views split over the devices (_devices)
        lambda xs: one_view(*xs, *consts),
        (stack, firsts),
        batch_size=k if batch_size is None else batch_size,
    )
    n = grid.n_windows
    pos = (jnp.asarray(grid.positions(), jnp.float32) if at is None else at).reshape(
        n, 2
    )  # (row, col)
    st = jnp.stack([pos[:, 1] / resample_s, pos[:, 0]], -1)
    d = disp.reshape(k, n, 2)
    d = jnp.stack([d[..., 1] / resample_s, d[..., 0]], -1)  # (Δs, Δt)
    to_nk = lambda x: jnp.moveaxis(x.reshape(k, n, *x.shape[3:]), 0, 1)  # noqa: E731
    return Disparities(
        st,
        jnp.moveaxis(d, 0, 1),
        to_nk(snr),
        to_nk(strength),
        to_nk(valid),
        texture.reshape(n),
        grid.counts,
    )


def view_pixels(st: Float[ArrayLike, "... 2"], resample_s: int = 1) -> Float[ArrayLike, "... 2"]:
    """Continuous lenslet coords (s, t) → view pixel coords (row, col)."""
    return jnp.stack([st[..., 1], st[..., 0] * resample_s], -1)
